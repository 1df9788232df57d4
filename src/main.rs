//! The `lcdrive` binary: parse, dispatch, map errors to an exit code. All logic is in the library.
use clap::Parser;

fn main() {
    lcdrive::nn::keep_freed_memory();
    let cli = lcdrive::cli::Cli::parse();
    if let Err(e) = lcdrive::nn::on_pool(|| lcdrive::cli::run(cli)) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
