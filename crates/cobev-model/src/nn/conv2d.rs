//! THE project's 2-D convolution modules: [`Conv2d`] and [`ConvTranspose2d`], with PyTorch
//! parameter names (`weight` [C_out, C_in/groups, kh, kw] / [C_in, C_out, kh, kw], `bias` [C_out])
//! built from a `VarBuilder`.
//!
//! Every convolution of the model goes through [`conv2d`] / [`conv_transpose2d`] below, so the
//! implementation can be switched in one place. They call `cobev_ops::conv2d` (the fast CPU
//! custom ops, or stock candle with its stride-2 backward bug worked around, chosen by
//! `COBEV_CONV`).

use super::CountParams;
use candle_core::{bail, Module, Result, Tensor};
use candle_nn::init::{FanInOut, Init};
use candle_nn::VarBuilder;
use cobev_ops::conv2d as ops;

/// How a convolution's weight (and bias) is initialised when the `VarBuilder` creates it.
/// Fans follow PyTorch's convention (`fan_in = weight.shape[1]·kh·kw`,
/// `fan_out = weight.shape[0]·kh·kw`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ConvInit {
    /// `nn.Conv2d` / `nn.ConvTranspose2d` defaults: weight and bias U(±1/√fan_in).
    TorchDefault,
    /// mmcv `kaiming_init` / torchvision ResNet: N(0, 2/fan_out), bias 0.
    KaimingNormalFanOut,
    /// `nn.init.kaiming_normal_(w)` (ASPP's `_init_weight`): N(0, 2/fan_in), bias 0.
    KaimingNormalFanIn,
    /// `nn.init.kaiming_uniform_(w, nonlinearity='relu')` (mmcv DeformConv2d): U(±√(6/fan_in)),
    /// bias 0.
    KaimingUniformFanIn,
    /// All zeros (mmcv's `conv_offset`).
    Zeros,
}

impl ConvInit {
    fn weight_init(&self, shape: &[usize]) -> Init {
        let s = candle_core::Shape::from(shape);
        let fan_in = FanInOut::FanIn.for_shape(&s).max(1) as f64;
        let fan_out = FanInOut::FanOut.for_shape(&s).max(1) as f64;
        match self {
            ConvInit::TorchDefault => {
                let b = 1.0 / fan_in.sqrt();
                Init::Uniform { lo: -b, up: b }
            }
            ConvInit::KaimingNormalFanOut => Init::Randn {
                mean: 0.0,
                stdev: (2.0 / fan_out).sqrt(),
            },
            ConvInit::KaimingNormalFanIn => Init::Randn {
                mean: 0.0,
                stdev: (2.0 / fan_in).sqrt(),
            },
            ConvInit::KaimingUniformFanIn => {
                let b = (6.0 / fan_in).sqrt();
                Init::Uniform { lo: -b, up: b }
            }
            ConvInit::Zeros => Init::Const(0.0),
        }
    }

    fn bias_init(&self, weight_shape: &[usize]) -> Init {
        match self {
            ConvInit::TorchDefault => {
                let s = candle_core::Shape::from(weight_shape);
                let b = 1.0 / (FanInOut::FanIn.for_shape(&s).max(1) as f64).sqrt();
                Init::Uniform { lo: -b, up: b }
            }
            _ => Init::Const(0.0),
        }
    }
}

/// Settings of a [`Conv2d`] (square stride, padding, dilation).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Conv2dConfig {
    pub stride: usize,
    pub padding: usize,
    pub dilation: usize,
    pub groups: usize,
    pub bias: bool,
    pub init: ConvInit,
}

impl Default for Conv2dConfig {
    /// `nn.Conv2d(.., stride=1, padding=0, dilation=1, groups=1, bias=True)`.
    fn default() -> Self {
        Conv2dConfig {
            stride: 1,
            padding: 0,
            dilation: 1,
            groups: 1,
            bias: true,
            init: ConvInit::TorchDefault,
        }
    }
}

impl Conv2dConfig {
    pub fn stride(mut self, s: usize) -> Self {
        self.stride = s;
        self
    }
    pub fn padding(mut self, p: usize) -> Self {
        self.padding = p;
        self
    }
    pub fn dilation(mut self, d: usize) -> Self {
        self.dilation = d;
        self
    }
    pub fn groups(mut self, g: usize) -> Self {
        self.groups = g;
        self
    }
    pub fn bias(mut self, b: bool) -> Self {
        self.bias = b;
        self
    }
    pub fn init(mut self, i: ConvInit) -> Self {
        self.init = i;
        self
    }
}

/// The convolution every module uses: `x` [B, C_in, H, W] ⊛ `weight` [C_out, C_in/groups, kh,
/// kw] (+ `bias` [C_out]). Output size `(n + 2p − d(k−1) − 1) / s + 1` per axis, as PyTorch.
pub fn conv2d(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    padding: usize,
    dilation: usize,
    groups: usize,
) -> Result<Tensor> {
    ops::conv2d(
        x,
        weight,
        bias,
        &ops::Conv2dParams::new(padding, stride, dilation, groups),
    )
}

/// `nn.Conv2d` with PyTorch parameter names.
#[derive(Debug, Clone)]
pub struct Conv2d {
    weight: Tensor,
    bias: Option<Tensor>,
    cfg: Conv2dConfig,
    frozen: bool,
}

impl Conv2d {
    /// Square kernel `k` (`nn.Conv2d(in_c, out_c, k, ..)`).
    pub fn new(
        in_c: usize,
        out_c: usize,
        k: usize,
        cfg: Conv2dConfig,
        vb: VarBuilder,
    ) -> Result<Self> {
        Self::new_rect(in_c, out_c, (k, k), cfg, vb)
    }

    /// Kernel `(kh, kw)`.
    pub fn new_rect(
        in_c: usize,
        out_c: usize,
        k: (usize, usize),
        cfg: Conv2dConfig,
        vb: VarBuilder,
    ) -> Result<Self> {
        if cfg.groups == 0 || !in_c.is_multiple_of(cfg.groups) || !out_c.is_multiple_of(cfg.groups)
        {
            bail!(
                "Conv2d {}: channels {in_c}→{out_c} not divisible by groups {}",
                vb.prefix(),
                cfg.groups
            );
        }
        let shape = [out_c, in_c / cfg.groups, k.0, k.1];
        let weight = vb.get_with_hints(&shape[..], "weight", cfg.init.weight_init(&shape))?;
        let bias = if cfg.bias {
            Some(vb.get_with_hints(out_c, "bias", cfg.init.bias_init(&shape))?)
        } else {
            None
        };
        Ok(Conv2d {
            weight,
            bias,
            cfg,
            frozen: false,
        })
    }

    /// From existing tensors (weight [C_out, C_in/groups, kh, kw]).
    pub fn from_tensors(weight: Tensor, bias: Option<Tensor>, cfg: Conv2dConfig) -> Result<Self> {
        let (out_c, ..) = weight.dims4()?;
        if let Some(b) = &bias {
            if b.dims() != [out_c] {
                bail!("Conv2d: bias {:?} for weight {:?}", b.dims(), weight.dims());
            }
        }
        let cfg = Conv2dConfig {
            bias: bias.is_some(),
            ..cfg
        };
        Ok(Conv2d {
            weight,
            bias,
            cfg,
            frozen: false,
        })
    }

    /// Stops gradients to the parameters (the forward uses detached copies sharing storage, so
    /// weights loaded later are still seen).
    pub fn freeze(&mut self) {
        self.frozen = true;
    }
    pub fn is_frozen(&self) -> bool {
        self.frozen
    }
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }
    pub fn config(&self) -> &Conv2dConfig {
        &self.cfg
    }
    pub fn out_channels(&self) -> usize {
        self.weight.dims()[0]
    }
    pub fn in_channels(&self) -> usize {
        self.weight.dims()[1] * self.cfg.groups
    }

    fn param(&self, t: &Tensor) -> Tensor {
        if self.frozen {
            t.detach()
        } else {
            t.clone()
        }
    }
}

impl Module for Conv2d {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let c = &self.cfg;
        let bias = self.bias.as_ref().map(|b| self.param(b));
        conv2d(
            x,
            &self.param(&self.weight),
            bias.as_ref(),
            c.stride,
            c.padding,
            c.dilation,
            c.groups,
        )
    }
}

/// Several convs of the same input and the same geometry (stride, padding, dilation,
/// groups = 1, input channels), run as one conv with their weights stacked along the output
/// channels: one im2col of `x` and one wider GEMM instead of one of each per conv (the
/// CenterPoint head's branches). Returns each conv's output (narrowed views of the stacked
/// one); the gradients reach every conv's own weight and bias through the concatenation.
pub fn forward_stacked(convs: &[&Conv2d], x: &Tensor) -> Result<Vec<Tensor>> {
    let Some(first) = convs.first() else {
        return Ok(Vec::new());
    };
    let c = first.cfg;
    let same = |k: &Conv2d| {
        (
            k.cfg.stride,
            k.cfg.padding,
            k.cfg.dilation,
            k.cfg.groups,
            k.cfg.bias,
        ) == (c.stride, c.padding, c.dilation, c.groups, c.bias)
            && k.weight.dims()[1..] == first.weight.dims()[1..]
    };
    if c.groups != 1 || !convs.iter().all(|k| same(k)) {
        return convs.iter().map(|k| k.forward(x)).collect();
    }
    let w: Vec<Tensor> = convs.iter().map(|k| k.param(&k.weight)).collect();
    let b: Option<Vec<Tensor>> = convs
        .iter()
        .map(|k| k.bias.as_ref().map(|b| k.param(b)))
        .collect();
    let bias = b.map(|b| Tensor::cat(&b, 0)).transpose()?;
    let y = conv2d(
        x,
        &Tensor::cat(&w, 0)?,
        bias.as_ref(),
        c.stride,
        c.padding,
        c.dilation,
        1,
    )?;
    let mut at = 0;
    convs
        .iter()
        .map(|k| {
            let n = k.out_channels();
            at += n;
            y.narrow(1, at - n, n)
        })
        .collect()
}

impl CountParams for Conv2d {
    fn num_params(&self) -> usize {
        self.weight.elem_count() + self.bias.as_ref().map_or(0, |b| b.elem_count())
    }
}

/// Settings of a [`ConvTranspose2d`] (square stride, padding, output padding, dilation).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConvTranspose2dConfig {
    pub stride: usize,
    pub padding: usize,
    pub output_padding: usize,
    pub dilation: usize,
    pub bias: bool,
    pub init: ConvInit,
}

impl Default for ConvTranspose2dConfig {
    /// `nn.ConvTranspose2d(.., stride=1, padding=0, output_padding=0, dilation=1, bias=True)`.
    fn default() -> Self {
        ConvTranspose2dConfig {
            stride: 1,
            padding: 0,
            output_padding: 0,
            dilation: 1,
            bias: true,
            init: ConvInit::TorchDefault,
        }
    }
}

/// The transposed convolution every module uses: `x` [B, C_in, H, W], `weight`
/// [C_in, C_out, kh, kw] (groups = 1) (+ `bias` [C_out]). Output
/// `(n − 1)s − 2p + d(k − 1) + op + 1` per axis.
pub fn conv_transpose2d(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    stride: usize,
    padding: usize,
    output_padding: usize,
    dilation: usize,
) -> Result<Tensor> {
    ops::conv_transpose2d(
        x,
        weight,
        bias,
        &ops::ConvTranspose2dParams::new(padding, output_padding, stride, dilation),
    )
}

/// `nn.ConvTranspose2d` (groups = 1) with PyTorch parameter names.
#[derive(Debug, Clone)]
pub struct ConvTranspose2d {
    weight: Tensor,
    bias: Option<Tensor>,
    cfg: ConvTranspose2dConfig,
    frozen: bool,
}

impl ConvTranspose2d {
    pub fn new(
        in_c: usize,
        out_c: usize,
        k: usize,
        cfg: ConvTranspose2dConfig,
        vb: VarBuilder,
    ) -> Result<Self> {
        let shape = [in_c, out_c, k, k];
        let weight = vb.get_with_hints(&shape[..], "weight", cfg.init.weight_init(&shape))?;
        let bias = if cfg.bias {
            Some(vb.get_with_hints(out_c, "bias", cfg.init.bias_init(&shape))?)
        } else {
            None
        };
        Ok(ConvTranspose2d {
            weight,
            bias,
            cfg,
            frozen: false,
        })
    }

    pub fn freeze(&mut self) {
        self.frozen = true;
    }
    pub fn weight(&self) -> &Tensor {
        &self.weight
    }
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }
    pub fn config(&self) -> &ConvTranspose2dConfig {
        &self.cfg
    }

    fn param(&self, t: &Tensor) -> Tensor {
        if self.frozen {
            t.detach()
        } else {
            t.clone()
        }
    }
}

impl Module for ConvTranspose2d {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let c = &self.cfg;
        let bias = self.bias.as_ref().map(|b| self.param(b));
        conv_transpose2d(
            x,
            &self.param(&self.weight),
            bias.as_ref(),
            c.stride,
            c.padding,
            c.output_padding,
            c.dilation,
        )
    }
}

impl CountParams for ConvTranspose2d {
    fn num_params(&self) -> usize {
        self.weight.elem_count() + self.bias.as_ref().map_or(0, |b| b.elem_count())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};
    use candle_nn::VarMap;

    /// Stacked convs give each conv's own output and the same gradients as running them apart.
    #[test]
    fn stacked_convs_equal_separate_ones_in_value_and_gradient() {
        let vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F64, &Device::Cpu);
        let cfg = Conv2dConfig::default().padding(1);
        let convs: Vec<Conv2d> = [3, 1, 2]
            .iter()
            .enumerate()
            .map(|(i, &o)| Conv2d::new(4, o, 3, cfg, vb.pp(i)).unwrap())
            .collect();
        let refs: Vec<&Conv2d> = convs.iter().collect();
        let x = Var::from_tensor(&Tensor::randn(0f64, 1.0, (2, 4, 5, 6), &Device::Cpu).unwrap())
            .unwrap();
        let stacked = forward_stacked(&refs, x.as_tensor()).unwrap();
        let apart: Vec<Tensor> = convs
            .iter()
            .map(|c| c.forward(x.as_tensor()).unwrap())
            .collect();
        let loss = |ys: &[Tensor]| -> Tensor {
            let mut l = Tensor::zeros((), DType::F64, &Device::Cpu).unwrap();
            for (i, y) in ys.iter().enumerate() {
                l = (l + (y.sqr().unwrap().sum_all().unwrap() * (i + 1) as f64).unwrap()).unwrap();
            }
            l
        };
        let max_diff = |a: &Tensor, b: &Tensor| -> f64 {
            let d = (a - b).unwrap().abs().unwrap().max_all().unwrap();
            d.to_scalar::<f64>().unwrap()
        };
        let (gs, ga) = (
            loss(&stacked).backward().unwrap(),
            loss(&apart).backward().unwrap(),
        );
        for (s, a) in stacked.iter().zip(&apart) {
            assert_eq!(s.dims(), a.dims());
            let d = max_diff(s, a);
            assert!(d < 1e-12, "{d}");
        }
        let mut vars: Vec<Tensor> = convs.iter().map(|c| c.weight.clone()).collect();
        vars.extend(convs.iter().map(|c| c.bias.clone().unwrap()));
        vars.push(x.as_tensor().clone());
        for v in &vars {
            let (s, a) = (gs.get(v).unwrap(), ga.get(v).unwrap());
            let d = max_diff(s, a);
            assert!(d < 1e-10, "{d}");
        }
    }
}
