//! The facecall command line (`cli`): parses and dispatches.

mod cli;

use clap::Parser;

fn main() {
    cli::LAUNCHED.get_or_init(std::time::Instant::now);
    tracing_subscriber::fmt()
        .with_env_filter(
            tracing_subscriber::EnvFilter::try_from_default_env()
                .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new(
                    // moq's warnings are about its own choices (our self-made relay
                    // certificate, socket buffers, a peer's session ending): ours say what
                    // matters to the user.
                    "warn,moq_tokio=error,moq_sock=error,moq_net=error,moq_relay=error,web_transport_moq=error",
                )),
        )
        .with_writer(std::io::stderr)
        .init();
    if let Err(e) = cli::Cli::parse().run() {
        if let Some(cli::Exit(code)) = e.downcast_ref::<cli::Exit>() {
            std::process::exit(*code);
        }
        eprintln!("facecall: {e:#}");
        std::process::exit(1);
    }
}
