//! From the lifted volumes to the BEV map: partial-pillar pooling (§III-B), CFS and the other
//! fusers with the volume reduction (§III-C; the 2-D BEV fusers of the fusion ablation in
//! `fusion_2d`), the BEV encoder (App. A).

pub mod bev_encoder;
pub mod cfs;
pub mod fusion;
pub mod fusion_2d;
pub mod partial_pillar_pooling;
pub mod volume_reduction;
