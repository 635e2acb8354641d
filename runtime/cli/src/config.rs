//! `valhil config`: the default configuration as TOML.

use anyhow::Result;

/// Prints [`valhil_core::config::Config::default_toml`].
pub fn print_default() -> Result<()> {
    print!("{}", valhil_core::config::Config::default_toml());
    Ok(())
}
