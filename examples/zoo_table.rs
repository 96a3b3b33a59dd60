//! Prints the behaviour-policy zoo as the markdown table docs/zoo.md holds, from
//! `datasets/policies/manifest.toml` (run from the repository root):
//! `cargo run --release --example zoo_table`.

fn main() {
    let text = std::fs::read_to_string("datasets/policies/manifest.toml").expect("run from the repository root");
    match offsafe::cli::zoo_table(&text) {
        Ok(table) => print!("{table}"),
        Err(e) => {
            eprintln!("error: {e}");
            std::process::exit(1);
        }
    }
}
