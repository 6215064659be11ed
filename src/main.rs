//! `bevvlm`: the BEV-VLM planning service and its tools (see `bevvlm --help`).

fn main() -> std::process::ExitCode {
    bevvlm::cli::main()
}
