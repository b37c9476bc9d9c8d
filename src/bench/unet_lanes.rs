//! The U-Net cases on two lanes (src/gpu/lanes.rs): each call's batch cut into two halves,
//! each half on its own context at once, as `adaplan run` shares a sampling call's rows and a
//! training step's micro-batches. A software adapter runs one context on about one core; two
//! fill two. Each row is timed beside the same PyTorch case as its one-lane row.

use super::unet::{DevInputs, HostInputs, Trainer};
use crate::gpu::GpuContext;
use crate::nn::checkpoint::ParamSet;
use crate::nn::unet::{TemporalUnet, UnetConfig};
use anyhow::Result;

/// Two contexts with a copy of one model on each.
pub(super) struct Pair<'a> {
    pub(super) ctx: [&'a GpuContext; 2],
    pub(super) net: [TemporalUnet; 2],
}

impl<'a> Pair<'a> {
    /// The model with parameter values `values` on both contexts.
    pub(super) fn new(
        ctx: [&'a GpuContext; 2],
        cfg: &UnetConfig,
        values: &[Vec<f32>],
    ) -> Result<Pair<'a>> {
        let net = [
            TemporalUnet::new(ctx[0], cfg.clone(), values)?,
            TemporalUnet::new(ctx[1], cfg.clone(), values)?,
        ];
        Ok(Pair { ctx, net })
    }

    /// `host`'s first half uploaded to the first context, the rest to the second.
    pub(super) fn halves(&self, host: &HostInputs) -> Result<[DevInputs; 2]> {
        let (b, cfg) = (host.batch(), &self.net[0].cfg);
        let h = b.div_ceil(2);
        Ok([
            DevInputs::new(self.ctx[0], cfg, &host.rows(0..h))?,
            DevInputs::new(self.ctx[1], cfg, &host.rows(h..b))?,
        ])
    }

    /// `f` on each lane at once (the first on this thread), with that lane's context, model and
    /// `each` item.
    fn both<I: Sync, T: Send>(
        &mut self,
        each: &[I; 2],
        f: impl Fn(&GpuContext, &mut TemporalUnet, &I) -> Result<T> + Sync,
    ) -> Result<[T; 2]> {
        let [n0, n1] = &mut self.net;
        let [c0, c1] = self.ctx;
        let f = &f;
        std::thread::scope(|s| {
            let side = s.spawn(move || f(c1, n1, &each[1]));
            let first = f(c0, n0, &each[0]);
            let second = side.join().unwrap_or_else(|p| std::panic::resume_unwind(p));
            Ok([first?, second?])
        })
    }

    /// Both halves' forward at once; the outputs (read back) in row order.
    pub(super) fn forward(&mut self, ins: &[DevInputs; 2], read: bool) -> Result<Vec<f32>> {
        let ys = self.both(ins, |ctx, net, d| {
            let mut batch = ctx.batch("bench unet forward (two lanes)");
            let y = net.record_forward(ctx, &mut batch, &d.inputs())?;
            batch.run()?;
            match read {
                true => ctx.read_f32(&y),
                false => Ok(Vec::new()),
            }
        })?;
        Ok(ys.concat())
    }
}

/// A training step over two lanes: each half's forward, loss and backward on its own lane
/// at half the gradient's share, the second half's gradient copied to the first lane and
/// added, Adam there, the parameters copied back.
pub(super) struct PairTrainer {
    trainer: [Trainer; 2],
    /// The second half's gradient on the first lane.
    part: ParamSet,
}

impl PairTrainer {
    pub(super) fn new(p: &Pair, b: usize) -> Result<PairTrainer> {
        let h = b.div_ceil(2);
        let trainer = [
            Trainer::new(p.ctx[0], &p.net[0], h)?,
            Trainer::new(p.ctx[1], &p.net[1], b - h)?,
        ];
        let specs = p.net[0].grads.specs();
        let part = ParamSet::zeros(p.ctx[0], &specs, "bench.grads.part")?;
        Ok(PairTrainer { trainer, part })
    }

    /// One step: the halves' passes at once, then the sum and Adam on the first lane. Like the
    /// one-lane step it reads no loss back; the second lane's gradient is its one readback.
    pub(super) fn step(&mut self, p: &mut Pair, ins: &[DevInputs; 2]) -> Result<()> {
        let tr = &self.trainer;
        let each = [(&tr[0], &ins[0], false), (&tr[1], &ins[1], true)];
        let [_, grads] = p.both(&each, |ctx, net, &(t, d, read)| {
            let mut batch = ctx.batch("bench unet train step (two lanes)");
            t.record_pass((ctx, net, d), &mut batch, 0.5)?;
            batch.run()?;
            match read {
                true => net.grads.read_flats(ctx),
                false => Ok(Vec::new()),
            }
        })?;
        let (ctx, [n0, n1]) = (p.ctx[0], &mut p.net);
        self.part.write_flats(ctx, &grads)?;
        let mut batch = ctx.batch("bench unet train step (two lanes, Adam)");
        n0.grads.record_add(ctx, &mut batch, &self.part)?;
        n0.record_adam(ctx, &mut batch, &self.trainer[0].adam)?;
        batch.run()?;
        n0.params.copy_to(ctx, (p.ctx[1], &n1.params))
    }

    /// The last step's loss over the batch: the halves' mean.
    pub(super) fn loss(&self, p: &Pair) -> Result<f32> {
        let l0 = p.ctx[0].read_f32(&self.trainer[0].loss)?[0];
        let l1 = p.ctx[1].read_f32(&self.trainer[1].loss)?[0];
        Ok(0.5 * (l0 + l1))
    }
}

/// "same bits as one lane" where `two` is `one` value for value, else the largest difference.
pub(super) fn agreement(one: &[f32], two: &[f32]) -> String {
    if one.len() != two.len() {
        return format!(
            "two lanes gave {} values, one lane {}",
            two.len(),
            one.len()
        );
    }
    let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
    if bits(one) == bits(two) {
        return "same bits as one lane".to_string();
    }
    let d = one
        .iter()
        .zip(two)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0f32, f32::max);
    format!("max abs diff {d:.1e} from one lane")
}
