use clap::Parser;

fn main() {
    let cli = adaplan::cli::Cli::parse();
    if let Err(e) = adaplan::cli::run(cli) {
        // One line for the user; the chain of causes joined by ": ".
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}
