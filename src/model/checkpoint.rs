//! Activation checkpointing: a piece of the network whose intermediate tensors are not kept for the backward but
//! recomputed there. The forward runs the piece and keeps only its outputs; the backward runs it again with a graph
//! on the saved inputs and back-propagates the incoming gradients through that graph.
//!
//! Candle's custom ops return gradients for their tensor arguments only, so the gradients of the parameters the
//! piece uses are collected in a per-thread sink and added by [`backward`], the training code's replacement for
//! `loss.backward()`.

use std::cell::{Cell, RefCell};
use std::collections::HashMap;
use std::sync::Arc;
use std::time::{Duration, Instant};

use candle_core::{backprop::GradStore, Result, Shape, Tensor, TensorId, Var};

/// A recomputable piece: inputs to outputs.
pub type Piece = Arc<dyn Fn(&[Tensor]) -> anyhow::Result<Vec<Tensor>> + Send + Sync>;

thread_local! {
    /// Parameter gradients produced inside checkpointed pieces during the running backward.
    static SINK: RefCell<HashMap<TensorId, Tensor>> = RefCell::new(HashMap::new());
    /// Whether this thread is running a checkpointed piece's forward, whose graph is thrown away.
    static FORWARD_ONLY: Cell<bool> = const { Cell::new(false) };
    /// Backward time spent inside checkpointed pieces (recompute + back-propagation), per stage, since the last
    /// [`backward`]: exclusive, a nested piece's time counts for its own stage only.
    static STAGE_TIMES: RefCell<Vec<(&'static str, Duration)>> = const { RefCell::new(Vec::new()) };
    /// For each piece whose backward is running on this thread (innermost last): time spent in nested pieces.
    static NESTED: RefCell<Vec<Duration>> = const { RefCell::new(Vec::new()) };
}

/// A parameter as the layers use it: inside a checkpointed piece's forward, a detached twin (zero-copy: the same
/// storage, no graph), so the piece runs the untracked kernels (fused LayerNorm and softmax, the banded f32
/// linears, the blocked attention) instead of building a graph through the parameters that is dropped at once.
/// Everywhere else (inference, and the recomputation in the backward), the parameter itself.
pub fn param(t: &Tensor) -> Tensor {
    if FORWARD_ONLY.with(Cell::get) {
        t.detach()
    } else {
        t.clone()
    }
}

/// Sets [`FORWARD_ONLY`] for its lifetime and restores the previous value (pieces can nest).
struct ForwardOnly(bool);

impl ForwardOnly {
    fn enter() -> Self {
        Self(FORWARD_ONLY.with(|f| f.replace(true)))
    }
}

impl Drop for ForwardOnly {
    fn drop(&mut self) {
        FORWARD_ONLY.with(|f| f.set(self.0));
    }
}

/// `loss.backward()` plus the parameter gradients of every checkpointed piece on the way. `params` are the
/// trainable variables (the sink is keyed by tensor id, the store needs the tensors).
pub fn backward(loss: &Tensor, params: &[Var]) -> Result<GradStore> {
    SINK.with(|s| s.borrow_mut().clear());
    STAGE_TIMES.with(|t| t.borrow_mut().clear());
    let mut grads = loss.backward()?;
    let sunk = SINK.with(|s| std::mem::take(&mut *s.borrow_mut()));
    for p in params {
        if let Some(g) = sunk.get(&p.id()) {
            let total = match grads.get(p.as_tensor()) {
                Some(existing) => (existing + g)?,
                None => g.clone(),
            };
            grads.insert(p.as_tensor(), total);
        }
    }
    Ok(grads)
}

/// The backward time of the last [`backward`] on this thread spent inside checkpointed pieces, per stage (in the
/// order in which a piece of each stage first finished its backward); the rest of the backward is the glue between them (losses, rendering,
/// un-checkpointed layers).
pub fn backward_stage_times() -> Vec<(&'static str, Duration)> {
    STAGE_TIMES.with(|t| t.borrow().clone())
}

/// Runs `f` as the backward of a piece of `stage` and books its exclusive time.
fn timed_backward<T>(stage: &'static str, f: impl FnOnce() -> T) -> T {
    NESTED.with(|n| n.borrow_mut().push(Duration::ZERO));
    let start = Instant::now();
    let out = f();
    let elapsed = start.elapsed();
    let nested = NESTED.with(|n| {
        let mut n = n.borrow_mut();
        let own = n.pop().unwrap_or_default();
        if let Some(parent) = n.last_mut() {
            *parent += elapsed;
        }
        own
    });
    STAGE_TIMES.with(|t| {
        let mut t = t.borrow_mut();
        let exclusive = elapsed.saturating_sub(nested);
        match t.iter_mut().find(|(s, _)| *s == stage) {
            Some((_, d)) => *d += exclusive,
            None => t.push((stage, exclusive)),
        }
    });
    out
}

/// Runs `piece` on `inputs`; when anything is tracked, its intermediates are recomputed in the backward instead of
/// kept. Inputs and outputs are any number of tensors of one dtype, on any device (the op is a
/// [`custom_grad`](super::custom_grad) pass-through: nothing in it is device-specific). `stage` names the network
/// part for [`backward_stage_times`].
pub fn checkpoint(stage: &'static str, inputs: &[Tensor], piece: Piece) -> anyhow::Result<Vec<Tensor>> {
    // the forward runs on detached inputs and detached parameters ([`param`]): no graph is built
    let detached: Vec<Tensor> = inputs.iter().map(|t| t.detach()).collect();
    let outputs: Vec<Tensor> = {
        let _untracked = ForwardOnly::enter();
        piece(&detached)?.iter().map(|t| t.detach()).collect()
    };
    let in_shapes: Vec<Shape> = inputs.iter().map(|t| t.shape().clone()).collect();
    let out_shapes: Vec<Shape> = outputs.iter().map(|t| t.shape().clone()).collect();
    let backward_shapes = out_shapes.clone();
    let packed = super::custom_grad::with_backward1(
        "checkpoint",
        &pack(inputs)?,
        pack(&outputs)?,
        Box::new(move |arg, grad| timed_backward(stage, || recompute_backward(&piece, arg, grad, &in_shapes, &backward_shapes))),
    )?;
    Ok(unpack(&packed, &out_shapes)?)
}

fn pack(ts: &[Tensor]) -> Result<Tensor> {
    let flat: Vec<Tensor> = ts.iter().map(|t| t.flatten_all()).collect::<Result<_>>()?;
    Tensor::cat(&flat, 0)
}

fn unpack(packed: &Tensor, shapes: &[Shape]) -> Result<Vec<Tensor>> {
    let mut off = 0;
    shapes
        .iter()
        .map(|s| {
            let n = s.elem_count();
            let t = packed.narrow(0, off, n)?.reshape(s.clone());
            off += n;
            t
        })
        .collect()
}

/// The backward of a checkpointed piece: runs it again with a graph on the saved (packed) inputs, back-propagates the
/// outputs' gradients through it, returns the inputs' gradients and sinks the parameters'.
fn recompute_backward(piece: &Piece, arg: &Tensor, grad_res: &Tensor, in_shapes: &[Shape], out_shapes: &[Shape]) -> Result<Option<Tensor>> {
    let inputs: Vec<Var> = unpack(&arg.detach(), in_shapes)?.iter().map(Var::from_tensor).collect::<Result<_>>()?;
    let tensors: Vec<Tensor> = inputs.iter().map(|v| v.as_tensor().clone()).collect();
    let outputs = piece(&tensors).map_err(|e| candle_core::Error::Msg(format!("checkpoint recompute: {e:#}")))?;
    let grads_out = unpack(&grad_res.detach(), out_shapes)?;
    let mut inner: Option<Tensor> = None;
    for (o, g) in outputs.iter().zip(&grads_out) {
        if !o.track_op() {
            continue;
        }
        // a scalar root whose gradient with respect to `o` is `g`: `(o * g).sum_all()` has the same gradient, but
        // its backward also multiplies and accumulates full-size gradients for `g` and through the product
        let g = g.clone();
        let zero = Tensor::zeros((), o.dtype(), o.device())?;
        let term = super::custom_grad::with_backward1("checkpoint-output-gradient", o, zero, Box::new(move |_, _| Ok(Some(g.clone()))))?;
        inner = Some(match inner {
            Some(acc) => (acc + term)?,
            None => term,
        });
    }
    let Some(inner) = inner else { return Ok(None) };
    let mut grads = inner.backward()?;
    let g_inputs: Vec<Tensor> = inputs
        .iter()
        .zip(in_shapes)
        .map(|(v, s)| match grads.remove(v.as_tensor()) {
            // candle's gradients can carry a graph (an operand of their op is tracked): detached, they do not
            // keep the recomputed activations alive
            Some(g) => Ok(g.detach()),
            None => Tensor::zeros(s.clone(), arg.dtype(), arg.device()),
        })
        .collect::<Result<_>>()?;
    // everything else the recompute reached is a parameter of the piece
    SINK.with(|sink| -> Result<()> {
        let mut sink = sink.borrow_mut();
        for id in grads.get_ids().copied().collect::<Vec<_>>() {
            let g = grads.get_id(id).expect("listed id").detach();
            let total = match sink.remove(&id) {
                Some(prev) => (prev + g)?,
                None => g,
            };
            sink.insert(id, total);
        }
        Ok(())
    })?;
    Ok(Some(pack(&g_inputs)?))
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};

    /// A checkpointed piece gives the same values and the same gradients (inputs and captured parameters) as the
    /// piece run directly.
    #[test]
    fn recomputed_gradients_equal_direct_ones() {
        let dev = Device::Cpu;
        let w = Var::from_tensor(&Tensor::randn(0f64, 1.0, (4, 3), &dev).unwrap()).unwrap();
        let x = Var::from_tensor(&Tensor::randn(0f64, 1.0, (5, 4), &dev).unwrap()).unwrap();
        let y = Var::from_tensor(&Tensor::randn(0f64, 1.0, 3, &dev).unwrap()).unwrap();
        let wt = w.as_tensor().clone();
        let piece: Piece = Arc::new(move |ins: &[Tensor]| {
            let h = ins[0].matmul(&wt)?.tanh()?;
            Ok(vec![h.broadcast_mul(&ins[1])?, h.sum_all()?])
        });
        let loss = |outs: &[Tensor]| (outs[0].sqr().unwrap().sum_all().unwrap() + (&outs[1] * 0.3).unwrap()).unwrap();
        let direct = piece(&[x.as_tensor().clone(), y.as_tensor().clone()]).unwrap();
        let ck = checkpoint("test", &[x.as_tensor().clone(), y.as_tensor().clone()], piece.clone()).unwrap();
        let (l1, l2) = (loss(&direct), loss(&ck));
        assert!((l1.to_scalar::<f64>().unwrap() - l2.to_scalar::<f64>().unwrap()).abs() < 1e-12);
        let g1 = l1.backward().unwrap();
        let params = [w.clone(), x.clone(), y.clone()];
        let g2 = backward(&l2, &params).unwrap();
        for v in &params {
            let a = g1.get(v.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap();
            let b = g2.get(v.as_tensor()).expect("gradient lost through the checkpoint").flatten_all().unwrap().to_vec1::<f64>().unwrap();
            for (p, q) in a.iter().zip(&b) {
                assert!((p - q).abs() < 1e-12, "{p} vs {q}");
            }
        }
        assert_eq!(ck[0].dtype(), DType::F64);
    }

    /// Each stage's backward time is booked once, exclusively: a piece checkpointed inside another piece counts for
    /// its own stage, not its parent's; a new backward starts from an empty table.
    #[test]
    fn backward_stage_times_name_each_stage_and_leave_nested_time_out() {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::randn(0f64, 1.0, (64, 64), &dev).unwrap()).unwrap();
        let inner: Piece = Arc::new(|ins: &[Tensor]| Ok(vec![ins[0].matmul(&ins[0])?.tanh()?]));
        let outer: Piece = Arc::new(move |ins: &[Tensor]| Ok(checkpoint("inner", &[ins[0].sin()?], inner.clone())?));
        let loss = checkpoint("outer", &[x.as_tensor().clone()], outer).unwrap()[0].sum_all().unwrap();
        let t = std::time::Instant::now();
        let grads = backward(&loss, std::slice::from_ref(&x)).unwrap();
        let total = t.elapsed();
        assert!(grads.get(x.as_tensor()).is_some());
        let times = backward_stage_times();
        let names: Vec<&str> = times.iter().map(|(s, _)| *s).collect();
        assert_eq!(names, ["inner", "outer"], "the inner piece finishes its backward first");
        let booked: Duration = times.iter().map(|(_, d)| *d).sum();
        assert!(booked <= total, "nested time counted twice: {times:?} in {total:?}");
        backward(&(x.as_tensor() * 2.0).unwrap().sum_all().unwrap(), std::slice::from_ref(&x)).unwrap();
        assert!(backward_stage_times().is_empty(), "a backward without pieces books nothing");
    }

    /// The forward of a checkpointed piece sees detached parameters (so it takes the untracked kernels), the
    /// recomputation in the backward the tracked ones; with layers whose untracked kernels differ from the tracked
    /// path (the banded f32 linear, the fused LayerNorm), the gradients still match the piece run directly.
    #[test]
    fn the_forward_runs_on_detached_parameters_and_the_gradients_still_match() {
        use crate::model::ops::{linear, LayerNorm};
        use candle_core::Module;
        let dev = Device::Cpu;
        let map = candle_nn::VarMap::new();
        let vb = candle_nn::VarBuilder::from_varmap(&map, DType::F32, &dev);
        let (fc, norm) = (linear(vb.pp("fc"), 8, 6).unwrap(), LayerNorm::new(vb.pp("norm"), 6, 1e-6).unwrap());
        for v in map.all_vars() {
            v.set(&Tensor::randn(0f32, 0.5, v.shape(), &dev).unwrap().broadcast_add(&Tensor::new(0.2f32, &dev).unwrap()).unwrap()).unwrap();
        }
        let probe = map.all_vars()[0].as_tensor().clone();
        let seen = Arc::new(std::sync::Mutex::new(Vec::new()));
        let record = seen.clone();
        let piece: Piece = Arc::new(move |ins: &[Tensor]| {
            record.lock().unwrap().push(param(&probe).track_op());
            Ok(vec![norm.forward(&fc.forward(&ins[0])?)?.tanh()?])
        });
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (5, 8), &dev).unwrap()).unwrap();
        let direct = piece(&[x.as_tensor().clone()]).unwrap();
        let ck = checkpoint("test", &[x.as_tensor().clone()], piece.clone()).unwrap();
        let loss = |o: &Tensor| o.sqr().unwrap().sum_all().unwrap();
        let g1 = loss(&direct[0]).backward().unwrap();
        let mut params = map.all_vars();
        params.push(x.clone());
        let g2 = backward(&loss(&ck[0]), &params).unwrap();
        // direct run: tracked; checkpointed forward: detached; recomputation in the backward: tracked
        assert_eq!(*seen.lock().unwrap(), [true, false, true]);
        for v in &params {
            let a = g1.get(v.as_tensor()).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let b = g2.get(v.as_tensor()).expect("gradient lost").flatten_all().unwrap().to_vec1::<f32>().unwrap();
            for (p, q) in a.iter().zip(&b) {
                assert!((p - q).abs() <= 1e-4 * (1.0 + p.abs()), "{p} vs {q}");
            }
        }
        let (a, b) = (direct[0].flatten_all().unwrap().to_vec1::<f32>().unwrap(), ck[0].flatten_all().unwrap().to_vec1::<f32>().unwrap());
        assert!(a.iter().zip(&b).all(|(p, q)| (p - q).abs() < 1e-5), "the untracked forward changed the values");
    }
}
