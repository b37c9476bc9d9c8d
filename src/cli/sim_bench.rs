//! `adaplan sim bench`: placeholder filled below.
use anyhow::Result;
use clap::Args;

#[derive(Args, Debug)]
pub struct BenchArgs {}

pub fn run(_a: &BenchArgs) -> Result<()> {
    anyhow::bail!("not yet")
}
