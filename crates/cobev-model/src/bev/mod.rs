//! From the lifted volumes to the BEV map: partial-pillar pooling (§III-B), CFS and the other
//! fusers with the volume reduction (§III-C), the BEV encoder (App. A).

pub mod bev_encoder;
pub mod cfs;
pub mod fusion;
pub mod partial_pillar_pooling;
pub mod volume_reduction;
