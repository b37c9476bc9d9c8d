//! `adaplan check FIXTURE.safetensors ...`: runs a reference fixture on the adapter in use and
//! prints the error of every output and gradient against its float64 values.

use crate::gpu::GpuContext;
use crate::nn::verify::{self, Report, Verdict};
use anyhow::{Result, bail};
use clap::Args;
use std::path::PathBuf;

#[derive(Args, Debug)]
pub struct CheckArgs {
    /// Fixture files (kernels-test/fixtures/ or shared/fixtures/torch/).
    #[arg(required = true)]
    pub files: Vec<PathBuf>,
    #[command(flatten)]
    pub cfg: super::ConfigArgs,
    /// Print only the summary line of each file, not every tensor.
    #[arg(long, short)]
    pub quiet: bool,
}

fn print_report(name: &str, r: &Report, quiet: bool) -> bool {
    if !quiet {
        println!(
            "{:<48} {:>10} {:>10} {:>10} {:>7}",
            "tensor", "max abs", "max |ref|", "rel", "tol"
        );
        for row in &r.rows {
            println!(
                "{:<48} {:>10.3e} {:>10.3e} {:>10.3e} {:>7.0e} {}",
                row.name,
                row.max_abs,
                row.max_ref,
                row.rel,
                row.tol,
                if row.ok() { "ok" } else { "FAIL" }
            );
        }
    }
    let failed = r.rows.iter().filter(|row| !row.ok()).count();
    let worst = r
        .rows
        .iter()
        .max_by(|a, b| (a.rel / a.tol).total_cmp(&(b.rel / b.tol)));
    let worst = worst.map_or(String::new(), |w| {
        format!("worst {} rel {:.2e} (tol {:.0e})", w.name, w.rel, w.tol)
    });
    let grads = if r.f64_param_grads {
        ""
    } else {
        "; parameter gradients vs float32 (no .f64grad companion)"
    };
    println!(
        "{name}: {} tensors, {failed} beyond tolerance, {worst}{grads}: {}",
        r.rows.len(),
        if failed == 0 { "PASS" } else { "FAIL" }
    );
    failed == 0
}

pub fn run(a: &CheckArgs) -> Result<()> {
    let cfg = a.cfg.load()?;
    let ctx = GpuContext::new(&cfg.gpu.options())?;
    println!("adapter: {}", crate::gpu::context::describe(&ctx.info));
    println!(
        "tolerance: forward {:.0e} x max|f64|; gradients {:.0e} x max(max|f64|, {:.0e} x largest parameter gradient)",
        verify::FORWARD_TOL,
        verify::GRAD_TOL,
        verify::GRAD_FLOOR
    );
    let (mut failed, mut unchecked) = (Vec::new(), Vec::new());
    for path in &a.files {
        let name = path.display().to_string();
        match verify::verify_file(&ctx, path)? {
            Verdict::Checked(report) => {
                if !print_report(&name, &report, a.quiet) {
                    failed.push(name);
                }
            }
            Verdict::Companion => {
                println!("{name}: float64 gradients, read with the U-Net file beside it")
            }
            Verdict::Unknown(what) => {
                println!("{name}: {what}: no check for this kind");
                unchecked.push(name);
            }
        }
    }
    if !failed.is_empty() {
        bail!("beyond tolerance: {}", failed.join(", "));
    }
    if !unchecked.is_empty() {
        bail!(
            "no check for {} (this command runs the temporal_unet, action_ensemble, \
             ddpm_schedule, ddpm_step and ddpm_sample fixtures and the ops {})",
            unchecked.join(", "),
            verify::ops::OPS.join(", ")
        );
    }
    Ok(())
}
