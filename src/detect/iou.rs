//! Overlap of oriented boxes: exact rotated-rectangle intersection in bird's
//! eye view (convex polygon clipping in f64), 3D IoU with the height overlap,
//! and OpenPCDet's axis-aligned "nearest BEV" IoU used by the target assigner.
//!
//! Shape contract: boxes are `Box3d` (centre, full extents, yaw CCW about +z
//! from +x); the BEV footprint is the `l` x `w` rectangle, `l` along the yaw
//! direction. The class field is ignored. IoU is 0 when the union is empty.

use crate::boxes::Box3d;

/// The four BEV corners of a box, counter-clockwise.
pub fn bev_corners(b: &Box3d) -> [[f64; 2]; 4] {
    let (s, c) = b.yaw.sin_cos();
    let (hl, hw) = (b.l / 2.0, b.w / 2.0);
    let local = [[hl, hw], [-hl, hw], [-hl, -hw], [hl, -hw]];
    local.map(|[u, v]| [b.x + c * u - s * v, b.y + s * u + c * v])
}

fn cross(o: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
}

/// Area of a simple polygon (shoelace), positive when counter-clockwise.
pub fn polygon_area(p: &[[f64; 2]]) -> f64 {
    let n = p.len();
    if n < 3 {
        return 0.0;
    }
    let mut s = 0.0;
    for i in 0..n {
        let (a, b) = (p[i], p[(i + 1) % n]);
        s += a[0] * b[1] - a[1] * b[0];
    }
    s / 2.0
}

/// Clips the convex polygon `subject` by the convex counter-clockwise polygon
/// `clip` (Sutherland-Hodgman) and returns the intersection polygon.
pub fn clip_convex(subject: &[[f64; 2]], clip: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let mut out: Vec<[f64; 2]> = subject.to_vec();
    let m = clip.len();
    for i in 0..m {
        if out.is_empty() {
            break;
        }
        let (e0, e1) = (clip[i], clip[(i + 1) % m]);
        let input = std::mem::take(&mut out);
        let n = input.len();
        for j in 0..n {
            let cur = input[j];
            let prev = input[(j + n - 1) % n];
            let dc = cross(e0, e1, cur);
            let dp = cross(e0, e1, prev);
            let cur_in = dc >= 0.0;
            let prev_in = dp >= 0.0;
            if cur_in != prev_in {
                // The edge prev->cur crosses the clip line; dp - dc != 0 here.
                let t = dp / (dp - dc);
                out.push([
                    prev[0] + t * (cur[0] - prev[0]),
                    prev[1] + t * (cur[1] - prev[1]),
                ]);
            }
            if cur_in {
                out.push(cur);
            }
        }
    }
    out
}

/// Area of the BEV intersection of two oriented boxes.
pub fn bev_intersection(a: &Box3d, b: &Box3d) -> f64 {
    if !(a.l > 0.0 && a.w > 0.0 && b.l > 0.0 && b.w > 0.0) {
        return 0.0;
    }
    // Boxes whose circumscribed circles are apart cannot overlap.
    let (dx, dy) = (a.x - b.x, a.y - b.y);
    let ra = 0.5 * a.l.hypot(a.w);
    let rb = 0.5 * b.l.hypot(b.w);
    if dx * dx + dy * dy >= (ra + rb) * (ra + rb) {
        return 0.0;
    }
    let poly = clip_convex(&bev_corners(a), &bev_corners(b));
    polygon_area(&poly).max(0.0)
}

/// BEV IoU of two oriented boxes.
pub fn bev_iou(a: &Box3d, b: &Box3d) -> f64 {
    let inter = bev_intersection(a, b);
    let union = a.l * a.w + b.l * b.w - inter;
    if union > 0.0 && inter > 0.0 {
        (inter / union).clamp(0.0, 1.0)
    } else {
        0.0
    }
}

/// Overlap of the vertical extents [z - h/2, z + h/2] of two boxes.
pub fn height_overlap(a: &Box3d, b: &Box3d) -> f64 {
    let top = (a.z + a.h / 2.0).min(b.z + b.h / 2.0);
    let bottom = (a.z - a.h / 2.0).max(b.z - b.h / 2.0);
    (top - bottom).max(0.0)
}

/// 3D IoU: BEV intersection times height overlap over the union of volumes.
pub fn iou_3d(a: &Box3d, b: &Box3d) -> f64 {
    let dz = height_overlap(a, b);
    if dz <= 0.0 {
        return 0.0;
    }
    let inter = bev_intersection(a, b) * dz;
    let union = a.l * a.w * a.h + b.l * b.w * b.h - inter;
    if union > 0.0 && inter > 0.0 {
        (inter / union).clamp(0.0, 1.0)
    } else {
        0.0
    }
}

/// OpenPCDet's `limit_period`: `val - floor(val / period + offset) * period`.
pub fn limit_period(val: f64, offset: f64, period: f64) -> f64 {
    val - (val / period + offset).floor() * period
}

/// The axis-aligned BEV box `[x_min, y_min, x_max, y_max]` OpenPCDet's
/// `boxes3d_lidar_to_aligned_bev_boxes` makes: the yaw is folded into
/// [-pi/2, pi/2) and the extents swapped when it is at least pi/4 from the x
/// axis.
pub fn aligned_bev_box(b: &Box3d) -> [f64; 4] {
    let rot = limit_period(b.yaw, 0.5, std::f64::consts::PI).abs();
    let (dx, dy) = if rot < std::f64::consts::FRAC_PI_4 {
        (b.l, b.w)
    } else {
        (b.w, b.l)
    };
    [
        b.x - dx / 2.0,
        b.y - dy / 2.0,
        b.x + dx / 2.0,
        b.y + dy / 2.0,
    ]
}

/// OpenPCDet's `boxes3d_nearest_bev_iou`: IoU of the aligned BEV boxes, the
/// union clamped below at 1e-6 as `boxes_iou_normal` does.
pub fn nearest_bev_iou(a: &Box3d, b: &Box3d) -> f64 {
    let (p, q) = (aligned_bev_box(a), aligned_bev_box(b));
    let ix = (p[2].min(q[2]) - p[0].max(q[0])).max(0.0);
    let iy = (p[3].min(q[3]) - p[1].max(q[1])).max(0.0);
    let inter = ix * iy;
    let area_p = (p[2] - p[0]) * (p[3] - p[1]);
    let area_q = (q[2] - q[0]) * (q[3] - q[1]);
    inter / (area_p + area_q - inter).max(1e-6)
}
