use clap::Parser;

// mimalloc: burn's training allocates many short-lived buffers; glibc's malloc churns mmap.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() {
    // Rust ignores SIGPIPE, so printing into a closed pipe (`offsafe dataset info F | head`)
    // would panic; with the default action the process ends quietly, as Unix tools do.
    #[cfg(unix)]
    // SAFETY: resetting a signal to its default action at startup, before any thread exists.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    offsafe::alloc::keep_freed_pages();
    let cli = offsafe::cli::Cli::parse();
    if let Err(e) = offsafe::cli::run(cli) {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
