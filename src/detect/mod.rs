//! Detection head decoding: anchors, box coder, rotated IoU and NMS.

pub mod anchors;
pub mod coder;
pub mod decode;
pub mod iou;
pub mod nms;

pub use anchors::{generate_anchors, AnchorGrid};
pub use decode::{above_score, Detection, HeadDecoder};
