//! Data-parallel training: the collectives a world of ranks needs, and three worlds that provide them.
//!
//! Each rank holds a whole copy of the model, draws its own share of each step's clips, and back-propagates them;
//! the ranks then **sum** their gradients ([`Collective::all_reduce_sum`]), every rank scales the sum by
//! 1/(W·A) (W ranks, A accumulation micro-steps each) and takes the same AdamW step, so the weights stay identical
//! without ever being sent again. A world of W ranks accumulating A clips trains on exactly the clips, and with the
//! same effective batch of W·A clips, as one process accumulating W·A (see `finetune::rank_draws`).
//!
//! - [`SingleProcess`]: the world of one (every collective is a no-op); what `finetune::run` uses.
//! - [`LocalWorld`]: W ranks as threads of one process, exchanging through shared memory. The sums are formed in
//!   rank order 0, 1, …, W−1, so they are deterministic and, with one micro-step per rank, bit-identical to what
//!   gradient accumulation adds up in one process. It is how the data-parallel logic is tested on the CPU.
//! - `NcclWorld` (with the `cuda` feature): one process per GPU, NCCL all-reduce on candle's CUDA buffers, the
//!   NCCL unique id handed from rank 0 to the others through a rendezvous file. NCCL adds in its own (ring/tree)
//!   order, so a GPU world equals one process accumulating W·A clips up to float rounding, not bit for bit; every
//!   rank still receives the same sums. **It is not built or run in this repository's CI** (no CUDA toolkit or
//!   GPU there): it is written against cudarc 0.19.10's `nccl` module and candle-core 0.11.1's CUDA storage, and
//!   was only type-checked (`cargo check --features cuda` with a stand-in `nvcc`), never linked against libnccl
//!   nor run.
//!
//! A rank that fails must not leave the others blocked in a collective: the training loop has the ranks agree on
//! each phase's and step's outcome ([`agree`]) so that every rank stops at the same step with an error naming the
//! cause. A rank that dies (killed, out of memory) still leaves NCCL ranks waiting: launch them so that the
//! launcher stops the others when one exits (see the README).

use std::sync::{Arc, Condvar, Mutex};

use anyhow::{bail, ensure, Result};
use candle_core::Tensor;

use super::optimizer::Gradients;

/// What data-parallel training needs from a world of ranks. Every collective must be called by every rank, in the
/// same order, with arguments of the same shape (the same names, shapes and dtypes; vectors of the same length).
pub trait Collective {
    /// This process's rank, `0..world_size()`.
    fn rank(&self) -> usize;
    fn world_size(&self) -> usize;
    /// Replaces every tensor of `grads` by its sum over the ranks.
    fn all_reduce_sum(&self, grads: &mut Gradients) -> Result<()>;
    /// Replaces `values` (a few step statistics) by their element-wise sum over the ranks.
    fn all_reduce_stats(&self, values: &mut [f64]) -> Result<()>;
    /// Replaces every tensor of `tensors` by rank 0's (the weights and optimizer state at the start of a run).
    fn broadcast_from_main(&self, tensors: &mut Gradients) -> Result<()>;
    /// Returns when every rank has called it.
    fn barrier(&self) -> Result<()>;
    /// Rank 0, the one that writes the log, images, checkpoints and the model.
    fn is_main(&self) -> bool {
        self.rank() == 0
    }
}

/// The world of one process.
#[derive(Clone, Copy, Debug, Default)]
pub struct SingleProcess;

impl Collective for SingleProcess {
    fn rank(&self) -> usize {
        0
    }
    fn world_size(&self) -> usize {
        1
    }
    fn all_reduce_sum(&self, _: &mut Gradients) -> Result<()> {
        Ok(())
    }
    fn all_reduce_stats(&self, _: &mut [f64]) -> Result<()> {
        Ok(())
    }
    fn broadcast_from_main(&self, _: &mut Gradients) -> Result<()> {
        Ok(())
    }
    fn barrier(&self) -> Result<()> {
        Ok(())
    }
}

/// Every rank learns whether every rank's `outcome` succeeded: `Ok` everywhere only when it is `Ok` everywhere.
/// A failed rank gets its own error back; the others get one naming the ranks that failed (so no rank is left
/// waiting in a collective the failed one will never join). With one process it returns `outcome` unchanged.
pub fn agree<T>(collective: &dyn Collective, outcome: Result<T>, what: &str) -> Result<T> {
    let w = collective.world_size();
    if w == 1 {
        return outcome;
    }
    let mut failed = vec![0f64; w];
    failed[collective.rank()] = if outcome.is_err() { 1.0 } else { 0.0 };
    collective.all_reduce_stats(&mut failed)?;
    match outcome {
        Err(e) => Err(e),
        Ok(v) => {
            let ranks: Vec<usize> = (0..w).filter(|&r| failed[r] > 0.0).collect();
            if !ranks.is_empty() {
                bail!("{what}: rank(s) {ranks:?} of {w} failed (their own output names the cause); every rank stopped");
            }
            Ok(v)
        }
    }
}

/// What the ranks of a [`LocalWorld`] put on the table.
enum Payload {
    Grads(Gradients),
    Stats(Vec<f64>),
    Broadcast(Gradients),
    Barrier,
}

impl Payload {
    fn kind(&self) -> &'static str {
        match self {
            Self::Grads(_) => "all_reduce_sum",
            Self::Stats(_) => "all_reduce_stats",
            Self::Broadcast(_) => "broadcast_from_main",
            Self::Barrier => "barrier",
        }
    }
}

struct Exchange {
    /// completed rounds
    round: u64,
    /// this round's deposits, by rank
    slots: Vec<Option<Payload>>,
    /// the last completed round's result (read by each rank before it can deposit into the next round)
    result: Option<Arc<Result<Payload, String>>>,
    /// ranks whose handle was dropped
    departed: Vec<bool>,
}

struct Shared {
    size: usize,
    state: Mutex<Exchange>,
    wake: Condvar,
}

/// A world of in-process ranks (threads).
pub struct LocalWorld;

impl LocalWorld {
    /// The `n` ranks of a new world, rank `r` at index `r`; move each into its own thread. Dropping a rank (e.g. its
    /// thread returned an error) makes the collectives the others wait in fail instead of waiting forever.
    #[allow(clippy::new_ret_no_self)]
    pub fn new(n: usize) -> Vec<LocalRank> {
        assert!(n >= 1, "a world has at least one rank");
        let shared = Arc::new(Shared {
            size: n,
            state: Mutex::new(Exchange { round: 0, slots: (0..n).map(|_| None).collect(), result: None, departed: vec![false; n] }),
            wake: Condvar::new(),
        });
        (0..n).map(|rank| LocalRank { rank, shared: shared.clone() }).collect()
    }
}

/// One rank of a [`LocalWorld`].
pub struct LocalRank {
    rank: usize,
    shared: Arc<Shared>,
}

/// Sums in rank order: `((p0 + p1) + p2) + …`, the order gradient accumulation adds micro-steps in.
fn combine(mut slots: Vec<Payload>) -> Result<Payload, String> {
    let kind = slots[0].kind();
    if let Some((r, p)) = slots.iter().enumerate().find(|(_, p)| p.kind() != kind) {
        return Err(format!("collectives out of step: rank 0 called {kind}, rank {r} {}", p.kind()));
    }
    let err = |e: candle_core::Error| e.to_string();
    match slots.remove(0) {
        Payload::Barrier => Ok(Payload::Barrier),
        Payload::Broadcast(t) => Ok(Payload::Broadcast(t)),
        Payload::Stats(mut acc) => {
            for (r, p) in slots.into_iter().enumerate() {
                let Payload::Stats(v) = p else { unreachable!() };
                if v.len() != acc.len() {
                    return Err(format!("all_reduce_stats: rank 0 has {} values, rank {} {}", acc.len(), r + 1, v.len()));
                }
                acc.iter_mut().zip(v).for_each(|(a, b)| *a += b);
            }
            Ok(Payload::Stats(acc))
        }
        Payload::Grads(mut acc) => {
            for (r, p) in slots.into_iter().enumerate() {
                let Payload::Grads(g) = p else { unreachable!() };
                if g.len() != acc.len() || g.keys().zip(acc.keys()).any(|(a, b)| a != b) {
                    let only = |x: &Gradients, y: &Gradients| x.keys().find(|k| !y.contains_key(*k)).cloned();
                    let which = only(&acc, &g).or_else(|| only(&g, &acc)).unwrap_or_default();
                    return Err(format!("all_reduce_sum: ranks 0 and {} hold different gradients (e.g. `{which}`)", r + 1));
                }
                for (name, t) in g {
                    let a = acc.get_mut(&name).expect("same keys");
                    if a.dims() != t.dims() || a.dtype() != t.dtype() {
                        return Err(format!(
                            "all_reduce_sum: `{name}` is {:?} {:?} on rank 0, {:?} {:?} on rank {}",
                            a.dims(),
                            a.dtype(),
                            t.dims(),
                            t.dtype(),
                            r + 1
                        ));
                    }
                    *a = (&*a + &t).map_err(err)?;
                }
            }
            Ok(Payload::Grads(acc))
        }
    }
}

impl LocalRank {
    /// Deposits `mine` for this round and returns the round's result once every rank has deposited.
    fn exchange(&self, mine: Payload) -> Result<Arc<Result<Payload, String>>> {
        let sh = &*self.shared;
        let mut st = sh.state.lock().map_err(|_| anyhow::anyhow!("a rank of the local world panicked"))?;
        let round = st.round;
        debug_assert!(st.slots[self.rank].is_none(), "rank {} deposits twice in one round", self.rank);
        st.slots[self.rank] = Some(mine);
        if st.slots.iter().all(Option::is_some) {
            let slots: Vec<Payload> = st.slots.iter_mut().map(|s| s.take().expect("all deposited")).collect();
            let result = Arc::new(combine(slots));
            st.result = Some(result.clone());
            st.round += 1;
            sh.wake.notify_all();
            return Ok(result);
        }
        loop {
            if st.round != round {
                return Ok(st.result.clone().expect("a completed round has a result"));
            }
            let gone: Vec<usize> = (0..sh.size).filter(|&r| st.departed[r]).collect();
            if !gone.is_empty() {
                bail!("rank(s) {gone:?} of the local world left while rank {} waited in a collective", self.rank);
            }
            st = sh.wake.wait(st).map_err(|_| anyhow::anyhow!("a rank of the local world panicked"))?;
        }
    }

    fn result(&self, mine: Payload) -> Result<Payload> {
        let kind = mine.kind();
        let r = self.exchange(mine)?;
        // tensors are immutable and shared by reference: every rank gets the same sums without copying
        let p = match &*r {
            Err(e) => bail!("{e}"),
            Ok(Payload::Barrier) => Payload::Barrier,
            Ok(Payload::Stats(v)) => Payload::Stats(v.clone()),
            Ok(Payload::Grads(g)) => Payload::Grads(g.clone()),
            Ok(Payload::Broadcast(g)) => Payload::Broadcast(g.clone()),
        };
        ensure!(p.kind() == kind, "collectives out of step: rank {} called {kind}, the round was {}", self.rank, p.kind());
        Ok(p)
    }
}

impl Drop for LocalRank {
    fn drop(&mut self) {
        if let Ok(mut st) = self.shared.state.lock() {
            st.departed[self.rank] = true;
            self.shared.wake.notify_all();
        }
    }
}

impl Collective for LocalRank {
    fn rank(&self) -> usize {
        self.rank
    }
    fn world_size(&self) -> usize {
        self.shared.size
    }
    fn all_reduce_sum(&self, grads: &mut Gradients) -> Result<()> {
        let Payload::Grads(sum) = self.result(Payload::Grads(std::mem::take(grads)))? else { unreachable!() };
        *grads = sum;
        Ok(())
    }
    fn all_reduce_stats(&self, values: &mut [f64]) -> Result<()> {
        let Payload::Stats(sum) = self.result(Payload::Stats(values.to_vec()))? else { unreachable!() };
        ensure!(sum.len() == values.len(), "all_reduce_stats: {} values in, {} out", values.len(), sum.len());
        values.copy_from_slice(&sum);
        Ok(())
    }
    fn broadcast_from_main(&self, tensors: &mut Gradients) -> Result<()> {
        let Payload::Broadcast(main) = self.result(Payload::Broadcast(tensors.clone()))? else { unreachable!() };
        if self.rank == 0 {
            return Ok(());
        }
        for (name, t) in tensors.iter_mut() {
            let m = main.get(name).ok_or_else(|| anyhow::anyhow!("broadcast_from_main: rank 0 has no `{name}`"))?;
            ensure!(m.dims() == t.dims(), "broadcast_from_main: `{name}` is {:?} on rank 0, {:?} here", m.dims(), t.dims());
            // a copy: rank 0's tensors may be its variables, which change in place
            *t = m.to_dtype(t.dtype())?.to_device(t.device())?.copy()?;
        }
        Ok(())
    }
    fn barrier(&self) -> Result<()> {
        self.result(Payload::Barrier).map(|_| ())
    }
}

/// Tensors packed into flat buffers of one dtype, at most `bucket` elements each (a tensor larger than that gets
/// a buffer of its own), so a collective runs a few large transfers instead of one per tensor.
#[cfg_attr(not(feature = "cuda"), allow(dead_code))]
pub(crate) fn buckets(tensors: &Gradients, bucket: usize) -> Result<Vec<Vec<String>>> {
    let mut out: Vec<Vec<String>> = Vec::new();
    let (mut len, mut dtype) = (0usize, None);
    for (name, t) in tensors {
        let n = t.elem_count();
        if out.is_empty() || len + n > bucket || dtype != Some(t.dtype()) {
            out.push(Vec::new());
            len = 0;
        }
        out.last_mut().expect("pushed").push(name.clone());
        len += n;
        dtype = Some(t.dtype());
    }
    Ok(out)
}

/// Flattens `names` of `tensors` into one contiguous vector.
#[cfg_attr(not(feature = "cuda"), allow(dead_code))]
pub(crate) fn pack(tensors: &Gradients, names: &[String]) -> Result<Tensor> {
    let flat = names.iter().map(|n| tensors[n].flatten_all()).collect::<candle_core::Result<Vec<_>>>()?;
    Ok(Tensor::cat(&flat, 0)?.contiguous()?)
}

/// Writes the slices of `flat` back into `names` of `tensors` (their shapes unchanged).
#[cfg_attr(not(feature = "cuda"), allow(dead_code))]
pub(crate) fn unpack(tensors: &mut Gradients, names: &[String], flat: &Tensor) -> Result<()> {
    let mut at = 0;
    for n in names {
        let t = tensors.get_mut(n).expect("packed from these tensors");
        let k = t.elem_count();
        *t = flat.narrow(0, at, k)?.reshape(t.dims())?;
        at += k;
    }
    ensure!(at == flat.elem_count(), "unpacked {at} of {} elements", flat.elem_count());
    Ok(())
}

#[cfg(feature = "cuda")]
pub use nccl::NcclWorld;

/// One process per GPU, NCCL underneath. Written against cudarc 0.19's `nccl` module (the cudarc candle-core
/// 0.11 uses) and candle's CUDA storage; not compiled where there is no CUDA toolkit.
#[cfg(feature = "cuda")]
mod nccl {
    use std::path::{Path, PathBuf};
    use std::time::{Duration, Instant};

    use anyhow::{bail, ensure, Context, Result};
    use candle_core::backend::BackendStorage;
    use candle_core::{CpuStorage, CudaStorage, CustomOp1, DType, Device, Layout, Shape, Tensor};
    use cudarc::nccl::{Comm, Id, ReduceOp};

    use super::{buckets, pack, unpack, Collective, Gradients};

    /// Elements per all-reduce buffer (256 MiB of f32).
    const BUCKET: usize = 1 << 26;
    /// How long ranks other than 0 wait for the rendezvous file.
    const RENDEZVOUS_WAIT: Duration = Duration::from_secs(600);

    /// A rank of a multi-process NCCL world.
    pub struct NcclWorld {
        comm: Comm,
        device: Device,
        rank: usize,
        size: usize,
    }

    fn nccl_err(what: &str, e: cudarc::nccl::result::NcclError) -> anyhow::Error {
        anyhow::anyhow!("NCCL {what} failed: {:?}", e.0)
    }

    impl NcclWorld {
        /// Joins the world: rank 0 creates the NCCL unique id and writes it to `rendezvous` (a path every rank sees:
        /// a shared filesystem across nodes), the others wait for the file and read it; then every rank opens its
        /// communicator on `device`'s CUDA stream (so collectives are ordered with candle's kernels). Rank 0 removes
        /// the file once the communicator is open (every rank has read it by then). A file left by an earlier,
        /// crashed run is refused by rank 0: remove it (other ranks may have read the stale id and must be
        /// restarted too).
        pub fn new(rank: usize, world_size: usize, rendezvous: &Path, device: &Device) -> Result<Self> {
            ensure!(world_size >= 1 && rank < world_size, "--rank {rank} is not in a world of {world_size}");
            let cuda = device.as_cuda_device().with_context(|| format!("rank {rank}: NCCL needs a CUDA device, not {device:?}"))?;
            let id = if rank == 0 {
                if rendezvous.exists() {
                    bail!(
                        "rendezvous file {} already exists (left by an earlier run?): remove it and start every rank again",
                        rendezvous.display()
                    );
                }
                let id = Id::new().map_err(|e| nccl_err("ncclGetUniqueId", e))?;
                let bytes: Vec<u8> = id.internal().iter().map(|&c| c as u8).collect();
                let tmp = PathBuf::from(format!("{}.tmp-{}", rendezvous.display(), std::process::id()));
                std::fs::write(&tmp, &bytes).with_context(|| format!("cannot write {}", tmp.display()))?;
                std::fs::rename(&tmp, rendezvous).with_context(|| format!("cannot create {}", rendezvous.display()))?;
                id
            } else {
                let t = Instant::now();
                let bytes = loop {
                    match std::fs::read(rendezvous) {
                        Ok(b) if b.len() == 128 => break b,
                        Ok(b) => bail!("{} holds {} bytes, not an NCCL id (128)", rendezvous.display(), b.len()),
                        Err(_) if t.elapsed() < RENDEZVOUS_WAIT => std::thread::sleep(Duration::from_millis(200)),
                        Err(e) => bail!(
                            "rank {rank}: no rendezvous file {} after {} s (is rank 0 running, and on a filesystem this node sees?): {e}",
                            rendezvous.display(),
                            RENDEZVOUS_WAIT.as_secs()
                        ),
                    }
                };
                let mut internal = [0 as core::ffi::c_char; 128];
                internal.iter_mut().zip(&bytes).for_each(|(d, &b)| *d = b as core::ffi::c_char);
                Id::uninit(internal)
            };
            let comm = Comm::from_rank(cuda.cuda_stream(), rank, world_size, id).map_err(|e| nccl_err("ncclCommInitRank", e))?;
            if rank == 0 {
                let _ = std::fs::remove_file(rendezvous);
            }
            Ok(Self { comm, device: device.clone(), rank, size: world_size })
        }

        /// In-place sum over the ranks of a contiguous tensor on this rank's device.
        fn sum(&self, t: &Tensor) -> Result<Tensor> {
            ensure!(t.device().same_device(&self.device), "all-reduce of a tensor on {:?}, the world is on {:?}", t.device(), self.device);
            Ok(t.apply_op1_no_bwd(&AllReduce { comm: &self.comm, op: Op::Sum })?)
        }
    }

    enum Op {
        Sum,
        /// everyone gets rank 0's values
        FromMain,
    }

    /// NCCL all-reduce / broadcast as a candle op on CUDA storage (the pattern of candle's `llama_multiprocess`).
    struct AllReduce<'a> {
        comm: &'a Comm,
        op: Op,
    }

    impl AllReduce<'_> {
        fn run<T: candle_core::cuda_backend::CudaDType + cudarc::driver::DeviceRepr + cudarc::driver::ValidAsZeroBits + cudarc::nccl::NcclType>(
            &self,
            s: &CudaStorage,
            l: &Layout,
        ) -> candle_core::Result<(CudaStorage, Shape)> {
            let (start, end) = l.contiguous_offsets().ok_or_else(|| candle_core::Error::Msg("all-reduce of a strided tensor".into()))?;
            let dev = s.device().clone();
            let src = s.as_cuda_slice::<T>()?.slice(start..end);
            let mut dst = dev.alloc_zeros::<T>(end - start)?;
            let r = match self.op {
                Op::Sum => self.comm.all_reduce(&src, &mut dst, &ReduceOp::Sum),
                Op::FromMain => self.comm.broadcast(Some(&src), &mut dst, 0),
            };
            r.map_err(|e| candle_core::Error::Msg(format!("NCCL collective failed: {:?}", e.0)))?;
            Ok((CudaStorage::wrap_cuda_slice(dst, dev), l.shape().clone()))
        }
    }

    impl CustomOp1 for AllReduce<'_> {
        fn name(&self) -> &'static str {
            "nccl-all-reduce"
        }
        fn cpu_fwd(&self, _: &CpuStorage, _: &Layout) -> candle_core::Result<(CpuStorage, Shape)> {
            Err(candle_core::Error::Msg("NCCL collectives need CUDA tensors".into()))
        }
        fn cuda_fwd(&self, s: &CudaStorage, l: &Layout) -> candle_core::Result<(CudaStorage, Shape)> {
            match s.dtype() {
                DType::F32 => self.run::<f32>(s, l),
                DType::F64 => self.run::<f64>(s, l),
                DType::BF16 => self.run::<half::bf16>(s, l),
                DType::F16 => self.run::<half::f16>(s, l),
                d => Err(candle_core::Error::Msg(format!("NCCL collective of {d:?} tensors is not supported"))),
            }
        }
    }

    impl NcclWorld {
        fn each_bucket(&self, tensors: &mut Gradients, op: fn(&Self, &Tensor) -> Result<Tensor>) -> Result<()> {
            for names in buckets(tensors, BUCKET)? {
                let flat = pack(tensors, &names)?.to_device(&self.device)?;
                let out = op(self, &flat)?;
                unpack(tensors, &names, &out)?;
            }
            Ok(())
        }
    }

    impl Collective for NcclWorld {
        fn rank(&self) -> usize {
            self.rank
        }
        fn world_size(&self) -> usize {
            self.size
        }
        fn all_reduce_sum(&self, grads: &mut Gradients) -> Result<()> {
            self.each_bucket(grads, Self::sum)
        }
        fn all_reduce_stats(&self, values: &mut [f64]) -> Result<()> {
            if values.is_empty() {
                return Ok(());
            }
            let t = Tensor::from_slice(&*values, values.len(), &self.device)?;
            let sum = self.sum(&t)?.to_vec1::<f64>()?; // the copy to the host waits for the stream
            values.copy_from_slice(&sum);
            Ok(())
        }
        fn broadcast_from_main(&self, tensors: &mut Gradients) -> Result<()> {
            self.each_bucket(tensors, |w, t| Ok(t.apply_op1_no_bwd(&AllReduce { comm: &w.comm, op: Op::FromMain })?))
        }
        fn barrier(&self) -> Result<()> {
            let mut one = [1.0];
            self.all_reduce_stats(&mut one)?;
            ensure!(one[0] == self.size as f64, "barrier: {} of {} ranks", one[0], self.size);
            Ok(())
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    #[test]
    fn buckets_pack_and_unpack_round_trip() {
        let dev = Device::Cpu;
        let mut g = Gradients::new();
        g.insert("a".into(), Tensor::arange(0f32, 6.0, &dev).unwrap().reshape((2, 3)).unwrap());
        g.insert("b".into(), Tensor::arange(6f32, 10.0, &dev).unwrap());
        g.insert("c".into(), Tensor::arange(10f32, 20.0, &dev).unwrap().reshape((5, 2)).unwrap());
        g.insert("d".into(), Tensor::zeros(3, DType::F64, &dev).unwrap());
        let b = buckets(&g, 10).unwrap();
        assert_eq!(b, vec![vec!["a".to_string(), "b".into()], vec!["c".into()], vec!["d".into()]]);
        let mut h = g.clone();
        for names in &b {
            let flat = (pack(&g, names).unwrap() * 2.0).unwrap();
            unpack(&mut h, names, &flat).unwrap();
        }
        for (n, t) in &g {
            assert_eq!(h[n].dims(), t.dims());
            let want = (t * 2.0).unwrap().to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
            assert_eq!(h[n].to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap(), want);
        }
    }
}
