//! `nn.Conv3d` with PyTorch parameter names (`weight` [O, C, kx, ky, kz], `bias` [O]) on
//! `[B, C, X, Y, Z]` volumes, built from a `VarBuilder`. The op is `cobev_ops::conv3d`.

use super::CountParams;
use candle_core::{bail, Module, Result, Tensor};
use candle_nn::init::Init;
use candle_nn::VarBuilder;
use cobev_ops::conv3d::{conv3d, Conv3dConfig};

/// A 3-D convolution (dilation 1, groups 1).
#[derive(Debug, Clone)]
pub struct Conv3d {
    weight: Tensor,
    bias: Option<Tensor>,
    cfg: Conv3dConfig,
}

impl Conv3d {
    /// `nn.Conv3d(c_in, c_out, kernel, stride, padding, bias)`; new weights get PyTorch's default
    /// init, U(±1/√fan_in) with fan_in = c_in·kx·ky·kz, for the weight and the bias.
    pub fn new(
        c_in: usize,
        c_out: usize,
        kernel: [usize; 3],
        cfg: Conv3dConfig,
        bias: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        if c_in == 0 || c_out == 0 || kernel.contains(&0) || cfg.stride.contains(&0) {
            bail!(
                "Conv3d {}: channels, kernel and stride must be ≥ 1 ({c_in}→{c_out}, {kernel:?}, {cfg:?})",
                vb.prefix()
            );
        }
        let fan_in = (c_in * kernel.iter().product::<usize>()) as f64;
        let bound = 1.0 / fan_in.sqrt();
        let init = Init::Uniform {
            lo: -bound,
            up: bound,
        };
        let weight = vb.get_with_hints(
            (c_out, c_in, kernel[0], kernel[1], kernel[2]),
            "weight",
            init,
        )?;
        let bias = if bias {
            Some(vb.get_with_hints(c_out, "bias", init)?)
        } else {
            None
        };
        Ok(Conv3d { weight, bias, cfg })
    }

    /// Cubic kernel `k`, the same stride and padding on every axis.
    pub fn cubic(
        c_in: usize,
        c_out: usize,
        k: usize,
        stride: usize,
        padding: usize,
        bias: bool,
        vb: VarBuilder,
    ) -> Result<Self> {
        Self::new(
            c_in,
            c_out,
            [k; 3],
            Conv3dConfig::uniform(stride, padding),
            bias,
            vb,
        )
    }

    pub fn weight(&self) -> &Tensor {
        &self.weight
    }
    pub fn bias(&self) -> Option<&Tensor> {
        self.bias.as_ref()
    }
    pub fn config(&self) -> &Conv3dConfig {
        &self.cfg
    }
}

impl Module for Conv3d {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        conv3d(x, &self.weight, self.bias.as_ref(), self.cfg)
    }
}

impl CountParams for Conv3d {
    fn num_params(&self) -> usize {
        self.weight.elem_count() + self.bias.as_ref().map_or(0, |b| b.elem_count())
    }
}
