//! A value computed by any means, given a backward of our choosing: the device-generic way to write an op whose
//! gradient candle cannot derive (or should not keep a graph for).
//!
//! The forward is computed beforehand, with candle ops on whatever device the inputs live on (or on the host, for
//! the rasterizer bridge); the candle custom op only hands that value back as its result, on the CPU and on CUDA
//! alike, and its backward is a closure of candle ops. So the op has no device-specific kernel at all: the same
//! code runs on every device, and [`dispatch`](super::dispatch) counts it as generic.

use std::sync::Mutex;

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, CudaStorage, CustomOp1, CustomOp2, CustomOp3, Layout, Result, Shape, Storage, Tensor};

/// Gradient of the inputs from (inputs, gradient of the value).
pub type Backward1 = Box<dyn Fn(&Tensor, &Tensor) -> Result<Option<Tensor>> + Send + Sync>;
pub type Backward2 = Box<dyn Fn(&Tensor, &Tensor, &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> + Send + Sync>;
pub type Backward3 =
    Box<dyn Fn(&Tensor, &Tensor, &Tensor, &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> + Send + Sync>;

struct PassThrough<B> {
    name: &'static str,
    /// the value, taken (not kept) by the forward: the graph then holds only the op's result
    value: Mutex<Option<Tensor>>,
    backward: B,
}

impl<B> PassThrough<B> {
    fn new(name: &'static str, value: Tensor, backward: B) -> Result<Self> {
        // a clone of the storage is the result, so it must start at the storage's first element
        let value = if value.is_contiguous() && value.layout().start_offset() == 0 { value } else { value.force_contiguous()? };
        Ok(Self { name, value: Mutex::new(Some(value)), backward })
    }

    fn take(&self) -> Result<Tensor> {
        super::dispatch::enter_generic(self.name);
        let taken = self.value.lock().unwrap_or_else(|e| e.into_inner()).take();
        taken.ok_or_else(|| candle_core::Error::Msg(format!("{}: forward run twice", self.name)))
    }

    fn cpu_value(&self) -> Result<(CpuStorage, Shape)> {
        let value = self.take()?;
        let (storage, layout) = value.storage_and_layout();
        match &*storage {
            Storage::Cpu(s) => Ok((s.try_clone(layout)?, value.shape().clone())),
            _ => candle_core::bail!("{}: the value is on {:?}, the inputs on the CPU", self.name, value.device().location()),
        }
    }

    fn cuda_value(&self) -> Result<(CudaStorage, Shape)> {
        let value = self.take()?;
        let (storage, layout) = value.storage_and_layout();
        match &*storage {
            Storage::Cuda(s) => Ok((s.try_clone(layout)?, value.shape().clone())),
            _ => candle_core::bail!("{}: the value is on {:?}, the inputs on a CUDA device", self.name, value.device().location()),
        }
    }
}

/// `value` as a function of `x` whose gradient is `backward(x, grad)`.
pub fn with_backward1(name: &'static str, x: &Tensor, value: Tensor, backward: Backward1) -> Result<Tensor> {
    x.apply_op1(PassThrough::new(name, value, backward)?)
}

/// `value` as a function of `a`, `b` whose gradients are `backward(a, b, grad)`.
pub fn with_backward2(name: &'static str, a: &Tensor, b: &Tensor, value: Tensor, backward: Backward2) -> Result<Tensor> {
    a.apply_op2(b, PassThrough::new(name, value, backward)?)
}

/// `value` as a function of `a`, `b`, `c` whose gradients are `backward(a, b, c, grad)`.
pub fn with_backward3(name: &'static str, a: &Tensor, b: &Tensor, c: &Tensor, value: Tensor, backward: Backward3) -> Result<Tensor> {
    a.apply_op3(b, c, PassThrough::new(name, value, backward)?)
}

impl CustomOp1 for PassThrough<Backward1> {
    fn name(&self) -> &'static str {
        self.name
    }
    fn cpu_fwd(&self, _: &CpuStorage, _: &Layout) -> Result<(CpuStorage, Shape)> {
        self.cpu_value()
    }
    fn cuda_fwd(&self, _: &CudaStorage, _: &Layout) -> Result<(CudaStorage, Shape)> {
        self.cuda_value()
    }
    fn bwd(&self, x: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        (self.backward)(x, grad)
    }
}

impl CustomOp2 for PassThrough<Backward2> {
    fn name(&self) -> &'static str {
        self.name
    }
    fn cpu_fwd(&self, _: &CpuStorage, _: &Layout, _: &CpuStorage, _: &Layout) -> Result<(CpuStorage, Shape)> {
        self.cpu_value()
    }
    fn cuda_fwd(&self, _: &CudaStorage, _: &Layout, _: &CudaStorage, _: &Layout) -> Result<(CudaStorage, Shape)> {
        self.cuda_value()
    }
    fn bwd(&self, a: &Tensor, b: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        (self.backward)(a, b, grad)
    }
}

impl CustomOp3 for PassThrough<Backward3> {
    fn name(&self) -> &'static str {
        self.name
    }
    fn cpu_fwd(&self, _: &CpuStorage, _: &Layout, _: &CpuStorage, _: &Layout, _: &CpuStorage, _: &Layout) -> Result<(CpuStorage, Shape)> {
        self.cpu_value()
    }
    fn cuda_fwd(
        &self,
        _: &CudaStorage,
        _: &Layout,
        _: &CudaStorage,
        _: &Layout,
        _: &CudaStorage,
        _: &Layout,
    ) -> Result<(CudaStorage, Shape)> {
        self.cuda_value()
    }
    fn bwd(&self, a: &Tensor, b: &Tensor, c: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        (self.backward)(a, b, c, grad)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    /// The value is handed back unchanged and the given backward is the one back-propagated, for each arity.
    #[test]
    fn pass_through_returns_the_value_and_runs_the_given_backward() {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&Tensor::new(&[1f64, 2.0, 3.0], &dev).unwrap()).unwrap();
        let y = Var::from_tensor(&Tensor::new(&[4f64, 5.0, 6.0], &dev).unwrap()).unwrap();
        // value x·y with the true gradient (y·g, x·g): the same as the composed product
        let value = (x.as_tensor() * y.as_tensor()).unwrap().detach();
        let out = with_backward2(
            "test-product",
            x.as_tensor(),
            y.as_tensor(),
            value,
            Box::new(|a, b, g| Ok((Some((b * g)?), Some((a * g)?)))),
        )
        .unwrap();
        assert_eq!(out.to_vec1::<f64>().unwrap(), [4.0, 10.0, 18.0]);
        let grads = (out.sqr().unwrap().sum_all().unwrap()).backward().unwrap();
        // d/dx Σ (xy)² = 2 x y²
        assert_eq!(grads.get(x.as_tensor()).unwrap().to_vec1::<f64>().unwrap(), [32.0, 100.0, 216.0]);
        assert_eq!(grads.get(y.as_tensor()).unwrap().to_vec1::<f64>().unwrap(), [8.0, 40.0, 108.0]);

        // a strided value is copied to a fresh buffer first, so its elements come back in order
        let strided = Tensor::new(&[[1f32, 2.0], [3.0, 4.0]], &dev).unwrap().t().unwrap();
        let z = Var::from_tensor(&Tensor::zeros((2, 2), candle_core::DType::F32, &dev).unwrap()).unwrap();
        let out = with_backward1("test-copy", z.as_tensor(), strided, Box::new(|_, g| Ok(Some((g * 3.0)?)))).unwrap();
        assert_eq!(out.to_vec2::<f32>().unwrap(), [[1.0, 3.0], [2.0, 4.0]]);
        let g = out.sum_all().unwrap().backward().unwrap();
        assert_eq!(g.get(z.as_tensor()).unwrap().to_vec2::<f32>().unwrap(), [[3.0, 3.0], [3.0, 3.0]]);
        // three inputs: value a + b·c with the backward (g, c·g, b·g)
        let c = Var::from_tensor(&Tensor::new(&[7f64, 8.0, 9.0], &dev).unwrap()).unwrap();
        let value = (x.as_tensor() + (y.as_tensor() * c.as_tensor()).unwrap()).unwrap().detach();
        let out = with_backward3(
            "test-fma",
            x.as_tensor(),
            y.as_tensor(),
            c.as_tensor(),
            value,
            Box::new(|_, b, c, g| Ok((Some(g.clone()), Some((c * g)?), Some((b * g)?)))),
        )
        .unwrap();
        assert_eq!(out.to_vec1::<f64>().unwrap(), [29.0, 42.0, 57.0]);
        let g = out.sum_all().unwrap().backward().unwrap();
        assert_eq!(g.get(x.as_tensor()).unwrap().to_vec1::<f64>().unwrap(), [1.0, 1.0, 1.0]);
        assert_eq!(g.get(y.as_tensor()).unwrap().to_vec1::<f64>().unwrap(), [7.0, 8.0, 9.0]);
        assert_eq!(g.get(c.as_tensor()).unwrap().to_vec1::<f64>().unwrap(), [4.0, 5.0, 6.0]);
        let counted = super::super::dispatch::counts_of(super::super::dispatch::PathKind::Generic);
        assert!(["test-product", "test-copy", "test-fma"].iter().all(|k| counted.contains_key(*k)), "{counted:?}");
    }
}
