use anyhow::Result;
use bas_service::{Client, ClientOptions};
use clap::Args;
use std::time::Duration;

#[derive(Args, Clone, Debug)]
pub struct InfoArgs {
    #[arg(long, default_value = bas_service::config::DEFAULT_SERVICE)]
    pub service: String,
    /// Seconds to wait for the server.
    #[arg(long, default_value_t = 2.0)]
    pub timeout: f64,
}

pub fn run(a: InfoArgs) -> Result<()> {
    let opts = ClientOptions {
        timeout: Duration::from_secs_f64(a.timeout.max(0.001)),
        ..ClientOptions::default()
    };
    let mut c = Client::connect(&a.service, opts)?;
    println!("{}", serde_json::to_string_pretty(&c.info()?)?);
    Ok(())
}
