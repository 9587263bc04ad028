//! The geometry of one 2-D convolution, shared by the im2col/col2im transforms and the
//! kernels.

/// Shapes and hyper-parameters of one 2-D convolution, input `[n, c, h, w]`, weight
/// `[o, c/groups, kh, kw]`, output `[n, o, oh, ow]`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub(crate) struct Geom {
    pub n: usize,
    pub c: usize,
    pub h: usize,
    pub w: usize,
    pub o: usize,
    pub kh: usize,
    pub kw: usize,
    pub sh: usize,
    pub sw: usize,
    pub ph: usize,
    pub pw: usize,
    pub dh: usize,
    pub dw: usize,
    pub groups: usize,
    pub oh: usize,
    pub ow: usize,
}

impl Geom {
    pub(crate) fn cg(&self) -> usize {
        self.c / self.groups
    }
    pub(crate) fn og(&self) -> usize {
        self.o / self.groups
    }
    /// GEMM inner dimension of one group: `c/groups · kh · kw`.
    pub(crate) fn kg(&self) -> usize {
        self.cg() * self.kh * self.kw
    }
    pub(crate) fn out_pixels(&self) -> usize {
        self.oh * self.ow
    }
    pub(crate) fn in_pixels(&self) -> usize {
        self.h * self.w
    }
    /// 1×1, stride 1, no padding: the input image is already the column matrix (`C × H·W`).
    pub(crate) fn pointwise(&self) -> bool {
        self.kh == 1 && self.kw == 1 && self.sh == 1 && self.sw == 1 && self.ph == 0 && self.pw == 0
    }
}
