//! OpenPCDet's `ResidualCoder` (7 values, angle not encoded by sin/cos).
//!
//! Shape contract: a code is `[dx/d, dy/d, dz/h_a, ln(l/l_a), ln(w/w_a),
//! ln(h/h_a), yaw - yaw_a]` with `d = sqrt(l_a^2 + w_a^2)`; the anchor's z
//! is its centre. `decode` keeps the anchor's class.

use crate::boxes::Box3d;

/// The number of values in a box code.
pub const CODE_SIZE: usize = 7;

/// Decodes a residual code against its anchor (`decode_torch`).
pub fn decode(code: &[f64; CODE_SIZE], anchor: &Box3d) -> Box3d {
    let diag = anchor.l.hypot(anchor.w);
    Box3d {
        class: anchor.class,
        x: code[0] * diag + anchor.x,
        y: code[1] * diag + anchor.y,
        z: code[2] * anchor.h + anchor.z,
        l: code[3].exp() * anchor.l,
        w: code[4].exp() * anchor.w,
        h: code[5].exp() * anchor.h,
        yaw: code[6] + anchor.yaw,
    }
}

/// Encodes a box against an anchor (`encode_torch`); sizes of both are
/// clamped below at 1e-5 first, as OpenPCDet does.
pub fn encode(gt: &Box3d, anchor: &Box3d) -> [f64; CODE_SIZE] {
    const MIN: f64 = 1e-5;
    let (la, wa, ha) = (anchor.l.max(MIN), anchor.w.max(MIN), anchor.h.max(MIN));
    let (lg, wg, hg) = (gt.l.max(MIN), gt.w.max(MIN), gt.h.max(MIN));
    let diag = la.hypot(wa);
    [
        (gt.x - anchor.x) / diag,
        (gt.y - anchor.y) / diag,
        (gt.z - anchor.z) / ha,
        (lg / la).ln(),
        (wg / wa).ln(),
        (hg / ha).ln(),
        gt.yaw - anchor.yaw,
    ]
}
