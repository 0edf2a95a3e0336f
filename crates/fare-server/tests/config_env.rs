//! The environment layer of the configuration: between the file and the flags. A test binary
//! of its own, because it sets a process-wide environment variable that every CLI parse
//! reads (as a unit test it raced the other config tests that parse flags).

use clap::Parser;
use fare_server::config::{Config, ServeArgs};

#[derive(Parser)]
struct Cli {
    #[command(flatten)]
    serve: ServeArgs,
}

#[test]
fn env_is_between_file_and_flags() {
    std::env::set_var("FARE_MAX_SESSIONS", "7");
    let from_env = Cli::try_parse_from(["x"]).unwrap().serve;
    let from_flag = Cli::try_parse_from(["x", "--max-sessions", "5"])
        .unwrap()
        .serve;
    std::env::remove_var("FARE_MAX_SESSIONS");
    let file = "[server]\nmax_sessions = 3\n";
    let sessions = |args: &ServeArgs| {
        Config::from_layers(Some(("f", file)), args)
            .unwrap()
            .server
            .max_sessions
    };
    assert_eq!(sessions(&from_env), 7);
    assert_eq!(sessions(&from_flag), 5);
    let without = Cli::try_parse_from(["x"]).unwrap().serve;
    assert_eq!(sessions(&without), 3);
}
