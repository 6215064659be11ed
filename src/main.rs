//! `bevvlm`: the BEV-VLM planning service and its tools (see `bevvlm --help`).

fn main() -> std::process::ExitCode {
    std::process::ExitCode::SUCCESS // WIP(lead): bevvlm::cli::main()
}
