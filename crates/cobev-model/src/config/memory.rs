//! What a config costs in memory, before anything is allocated.
//!
//! candle's allocations abort the process when they fail, so a config that cannot fit (a
//! 4096 × 4096 BEV grid, a 4K input) must be refused while it is still a config. The estimate
//! counts the f32 activations of one sample's forward pass stage by stage, from the shapes the
//! config implies: every stage output times the number of same-sized tensors the stage keeps
//! alive (convolution, BatchNorm and activation outputs, residual sums), which is what the
//! autograd graph retains for the backward pass. It is an estimate, not an accounting: it is
//! meant to be within a small factor of the real peak (see `docs/performance.md`, "Memory"),
//! enough to tell a config that fits from one that needs a thousand times the machine.

use crate::config::{DetectorConfig, LiftingMode};

/// f32.
const BYTES: u64 = 4;
/// Same-sized tensors a conv–BN–ReLU layer leaves alive (conv out, BN out, ReLU out).
const PER_CONV: u64 = 3;

/// Per-sample activation estimate of a config's forward pass.
#[derive(Debug, Clone, PartialEq)]
pub struct MemoryEstimate {
    /// Bytes per stage, in pipeline order (backbone, image neck, depth/height net, voxel
    /// volumes and fusion, BEV encoder, head).
    pub stages: Vec<(&'static str, u64)>,
}

/// The most one sample's forward activations may need for a config to be accepted at all
/// (before any machine's memory is considered): 64 GiB.
pub const MAX_SAMPLE_BYTES: u64 = 64 << 30;

impl MemoryEstimate {
    pub fn of(cfg: &DetectorConfig) -> Self {
        let [h, w] = cfg.frustum.final_dim.map(|d| d as u64);
        let pixels = h * w;
        let (fh, fw) = cfg.frustum.feature_size();
        let feat = (fh * fw) as u64;
        let mut stages = Vec::new();

        // ResNet: the stem at stride 2 and 4, then the stages at 4, 8, 16, 32.
        // Tensors of the output's size per block, times 4: a basic block has two convs and
        // the sum (2·3 + 1); a bottleneck two convs at a quarter of the width, one at the width
        // and the sum (2·3/4 + 3 + 1).
        let (blocks, widths, per_block_x4): ([u64; 4], [u64; 4], u64) = match cfg.backbone.depth {
            18 => ([2, 2, 2, 2], [64, 128, 256, 512], 4 * (2 * PER_CONV + 1)),
            34 => ([3, 4, 6, 3], [64, 128, 256, 512], 4 * (2 * PER_CONV + 1)),
            50 => (
                [3, 4, 6, 3],
                [256, 512, 1024, 2048],
                2 * PER_CONV + 4 * (PER_CONV + 1),
            ),
            _ => (
                [3, 4, 23, 3],
                [256, 512, 1024, 2048],
                2 * PER_CONV + 4 * (PER_CONV + 1),
            ),
        };
        let mut backbone = 3 * pixels + PER_CONV * 64 * pixels / 4 + 64 * pixels / 16;
        for (i, (b, c)) in blocks.iter().zip(widths).enumerate() {
            let area = pixels / (16 << (2 * i));
            backbone += b * per_block_x4 * c * area / 4;
        }
        stages.push(("backbone", backbone * BYTES));

        let neck_c: u64 = cfg.image_neck.out_channels.iter().map(|&c| c as u64).sum();
        stages.push(("image_neck", (PER_CONV + 1) * neck_c * feat * BYTES));

        // Depth/height net: reduce conv, camera-aware SE, residual blocks and ASPP at the mid
        // width (about ten conv layers), then the bin logits, their softmax and the context.
        let mid = cfg.lifting.mid_channels as u64;
        let ctx = cfg.lifting.context_channels as u64;
        let bins = cfg.frustum.depth.count() as u64 + cfg.frustum.height.count as u64;
        stages.push((
            "depth_height_net",
            (10 * PER_CONV * mid + 3 * bins + 2 * ctx) * feat * BYTES,
        ));

        // Voxel volumes (one per lifting branch) and, for the hybrid mode, the fusion (CFS
        // works on the volumes at full resolution, then reduces z).
        let [nx, ny, nz] = cfg.grid.size().map(|n| n as u64);
        let cells = nx * ny * nz;
        let volumes = match cfg.lifting.mode {
            LiftingMode::Hybrid => 2 + 12,
            // The volume reduction alone: most of the fuser's share.
            _ if cfg.reduces_volume() => 1 + 9,
            _ => 1 + 3,
        };
        stages.push(("voxel_volumes_and_fusion", volumes * ctx * cells * BYTES));

        // BEV encoder: the stem at stride 2, the stages, the neck back at stride 1.
        let bev = nx * ny;
        let strides = cfg.bev_encoder.level_strides();
        let base = cfg.bev_encoder.base_channels as u64;
        let mut enc = PER_CONV * base * bev / 4;
        for (i, s) in strides.iter().enumerate().skip(1) {
            let c = base << (i - 1);
            let depth_blocks = if cfg.bev_encoder.depth >= 34 { 4 } else { 2 };
            enc += depth_blocks * (2 * PER_CONV + 1) * c * bev / (*s as u64 * *s as u64);
        }
        let bev_neck: u64 = cfg
            .bev_encoder
            .neck_out_channels
            .iter()
            .map(|&c| c as u64)
            .sum();
        enc += (PER_CONV + 1) * bev_neck * bev;
        stages.push(("bev_encoder", enc * BYTES));

        // Head: the shared conv and, per task, a head_conv-wide conv per output plus the output.
        let share = cfg.head.share_conv_channels as u64;
        let tasks = cfg.head.tasks.len() as u64;
        let outputs = 6 + u64::from(cfg.head.velocity);
        let head = PER_CONV * share + tasks * outputs * (PER_CONV * cfg.head.head_conv as u64 + 2);
        stages.push(("head", head * bev * BYTES));
        MemoryEstimate { stages }
    }

    /// One sample's forward activations.
    pub fn per_sample(&self) -> u64 {
        self.stages.iter().map(|(_, b)| b).sum()
    }

    /// Inference on `batch` samples (an upper bound: stages free their inputs as they go).
    pub fn inference(&self, batch: usize) -> u64 {
        self.per_sample().saturating_mul(batch as u64)
    }

    /// A training step on `batch` samples with `params` trainable weights: the retained
    /// activations, their gradients and the kernels' temporaries (three times the forward),
    /// plus weights, gradients and AdamW's two moments (four f32 per weight).
    pub fn training(&self, batch: usize, params: usize) -> u64 {
        self.inference(batch)
            .saturating_mul(3)
            .saturating_add(params as u64 * 4 * BYTES)
    }

    /// The largest stage.
    pub fn largest(&self) -> (&'static str, u64) {
        self.stages
            .iter()
            .copied()
            .max_by_key(|(_, b)| *b)
            .unwrap_or(("none", 0))
    }
}

/// `bytes` as GiB with two decimals (error messages, logs).
pub fn gib(bytes: u64) -> String {
    format!("{:.2} GiB", bytes as f64 / (1u64 << 30) as f64)
}
