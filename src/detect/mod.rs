//! Detection head decoding: anchors, box coder, rotated IoU and NMS.
