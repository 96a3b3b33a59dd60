use clap::Parser;

// mimalloc: burn's training allocates many short-lived buffers; glibc's malloc churns mmap.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() {
    let cli = offsafe::cli::Cli::parse();
    if let Err(e) = offsafe::cli::run(cli) {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
