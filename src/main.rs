//! The `lcdrive` binary: parse, dispatch, map errors to an exit code (1, or 75 for a stop
//! request that left a checkpoint to resume from). All logic is in the library.
use clap::Parser;

fn main() {
    lcdrive::nn::keep_freed_memory();
    let cli = lcdrive::cli::Cli::parse();
    if let Err(e) = lcdrive::nn::on_pool(cli.threads, || lcdrive::cli::run(cli)) {
        if lcdrive::interrupt::is_interrupted(&e) {
            eprintln!("stopped: {e:#}");
            std::process::exit(lcdrive::interrupt::EXIT_STATUS);
        }
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
