//! The CenterPoint head and what surrounds it (App. A, B): the head, its targets, the losses,
//! the decoding.

pub mod centerpoint_head;
pub mod decode;
pub mod losses;
pub mod targets;
