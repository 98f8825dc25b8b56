//! The `filmline` binary: everything lives in the library.

fn main() -> std::process::ExitCode {
    filmline::cli::run()
}
