//! mmcv `DeformConv2dPack` (registered as `DCN`): a DCNv1 (no modulation mask) whose offsets come
//! from a plain conv on the same input. Parameters: `weight` [C_out, C_in/groups, k, k] (no bias)
//! and `conv_offset.{weight,bias}` (a k×k conv to 2·dg·k² channels, zero-initialised, so the
//! module starts as a plain grouped convolution). The op is `cobev_ops::dcn`.

use super::{Conv2d, Conv2dConfig, ConvInit, CountParams};
use candle_core::{bail, Module, Result, Tensor};
use candle_nn::VarBuilder;
use cobev_ops::dcn::{deform_conv2d, DeformConv2dConfig};

#[derive(Debug, Clone)]
pub struct DeformConv2dPack {
    weight: Tensor,
    pub conv_offset: Conv2d,
    cfg: DeformConv2dConfig,
    frozen: bool,
}

impl DeformConv2dPack {
    /// `DeformConv2dPack(in_c, out_c, k, stride, padding, dilation, groups, deform_groups,
    /// bias=False)`.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        in_c: usize,
        out_c: usize,
        k: usize,
        stride: usize,
        padding: usize,
        dilation: usize,
        groups: usize,
        deform_groups: usize,
        vb: VarBuilder,
    ) -> Result<Self> {
        if groups == 0 || !in_c.is_multiple_of(groups) || !out_c.is_multiple_of(groups) {
            bail!(
                "DCN {}: channels {in_c}→{out_c} not divisible by groups {groups}",
                vb.prefix()
            );
        }
        if deform_groups == 0 || !in_c.is_multiple_of(deform_groups) {
            bail!(
                "DCN {}: {in_c} input channels not divisible by deform_groups {deform_groups}",
                vb.prefix()
            );
        }
        let shape = [out_c, in_c / groups, k, k];
        // mmcv DeformConv2d.reset_parameters: kaiming_uniform_(nonlinearity='relu').
        let fan_in = (in_c / groups * k * k) as f64;
        let b = (6.0 / fan_in).sqrt();
        let weight = vb.get_with_hints(
            &shape[..],
            "weight",
            candle_nn::init::Init::Uniform { lo: -b, up: b },
        )?;
        let conv_offset = Conv2d::new(
            in_c,
            deform_groups * 2 * k * k,
            k,
            Conv2dConfig::default()
                .stride(stride)
                .padding(padding)
                .dilation(dilation)
                .init(ConvInit::Zeros),
            vb.pp("conv_offset"),
        )?;
        Ok(DeformConv2dPack {
            weight,
            conv_offset,
            cfg: DeformConv2dConfig::square(stride, padding, dilation, groups, deform_groups),
            frozen: false,
        })
    }

    /// The DCN of DepthHeightNet (architecture.md §2): 3×3, stride 1, pad 1, groups 4,
    /// deform_groups 1.
    pub fn depth_height_net(channels: usize, vb: VarBuilder) -> Result<Self> {
        Self::new(channels, channels, 3, 1, 1, 1, 4, 1, vb)
    }

    pub fn weight(&self) -> &Tensor {
        &self.weight
    }
    pub fn config(&self) -> &DeformConv2dConfig {
        &self.cfg
    }
    pub fn freeze(&mut self) {
        self.frozen = true;
        self.conv_offset.freeze();
    }

    /// The output and the offsets `conv_offset(x)` it used.
    pub fn forward_with_offset(&self, x: &Tensor) -> Result<(Tensor, Tensor)> {
        let offset = self.conv_offset.forward(x)?;
        let w = if self.frozen {
            self.weight.detach()
        } else {
            self.weight.clone()
        };
        let y = deform_conv2d(x, &offset, &w, &self.cfg)?;
        Ok((y, offset))
    }
}

impl Module for DeformConv2dPack {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        Ok(self.forward_with_offset(x)?.0)
    }
}

impl CountParams for DeformConv2dPack {
    fn num_params(&self) -> usize {
        self.weight.elem_count() + self.conv_offset.num_params()
    }
}
