use clap::Parser;

fn main() {
    let cli = offsafe::cli::Cli::parse();
    if let Err(e) = offsafe::cli::run(cli) {
        eprintln!("error: {e}");
        std::process::exit(1);
    }
}
