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
    aligned_iou(&aligned_bev_box(a), &aligned_bev_box(b))
}

/// IoU of two axis-aligned BEV boxes `[x_min, y_min, x_max, y_max]`, the
/// union clamped below at 1e-6 (`boxes_iou_normal`).
pub fn aligned_iou(p: &[f64; 4], q: &[f64; 4]) -> f64 {
    let ix = (p[2].min(q[2]) - p[0].max(q[0])).max(0.0);
    let iy = (p[3].min(q[3]) - p[1].max(q[1])).max(0.0);
    let inter = ix * iy;
    let area_p = (p[2] - p[0]) * (p[3] - p[1]);
    let area_q = (q[2] - q[0]) * (q[3] - q[1]);
    inter / (area_p + area_q - inter).max(1e-6)
}

// ---------------------------------------------------------------------------
// K-Radar's rotated IoU, as its KITTI evaluation computes it.
//
// A literal f32 port of `rotate_iou_gpu_eval` in K-Radar's
// `utils/kitti_eval/nms_gpu.py` (run by numba's CUDA simulator on a CPU), fed
// the way `eval_revised.py` / `eval.py` feed it from K-Radar's rows: the BEV
// box is `[y, x, l, w, yaw]` (the rows put the radar y first), so every
// rectangle is turned 90 degrees about its centre. It keeps the code's
// point-in-box tolerance of an absolute 1e-6 on f32 squared lengths, below the
// f32 rounding of the corner coordinates, so two bit-identical boxes often get
// an IoU of 0 or 1/3 instead of 1 (a known bug of the OpenPCDet-derived code).
// Only the K-Radar compatibility protocols use these functions.
// ---------------------------------------------------------------------------

/// The rotated BEV box `[centre_0, centre_1, dim_0, dim_1, angle]` K-Radar's
/// KITTI evaluation builds from a row: `[y, x, l, w, yaw]`, cast to f32 as
/// `rotate_iou_gpu_eval` does.
pub fn kitti_rbox(b: &Box3d) -> [f32; 5] {
    [b.y as f32, b.x as f32, b.l as f32, b.w as f32, b.yaw as f32]
}

/// `rbbox_to_corners`: the four corners, "clockwise" about the centre.
fn kitti_corners(r: &[f32; 5]) -> [f32; 8] {
    // math.cos of an f32 is computed in f64; numpy then rounds it to f32
    // when it meets an f32 operand.
    let a = r[4] as f64;
    let (c, s) = (a.cos() as f32, a.sin() as f32);
    let (cx, cy, xd, yd) = (r[0], r[1], r[2], r[3]);
    let xs = [-xd / 2.0, -xd / 2.0, xd / 2.0, xd / 2.0];
    let ys = [-yd / 2.0, yd / 2.0, yd / 2.0, -yd / 2.0];
    let mut out = [0f32; 8];
    for i in 0..4 {
        out[2 * i] = c * xs[i] + s * ys[i] + cx;
        out[2 * i + 1] = -s * xs[i] + c * ys[i] + cy;
    }
    out
}

/// `point_in_quadrilateral` with its absolute tolerance of 1e-6.
fn kitti_point_in_quad(px: f32, py: f32, q: &[f32; 8]) -> bool {
    let (ab0, ab1) = (q[2] - q[0], q[3] - q[1]);
    let (ad0, ad1) = (q[6] - q[0], q[7] - q[1]);
    let (ap0, ap1) = (px - q[0], py - q[1]);
    let abab = ab0 * ab0 + ab1 * ab1;
    let abap = ab0 * ap0 + ab1 * ap1;
    let adad = ad0 * ad0 + ad1 * ad1;
    let adap = ad0 * ap0 + ad1 * ap1;
    let eps = -1e-6f32;
    abab - abap >= eps && abap >= eps && adad - adap >= eps && adap >= eps
}

/// `line_segment_intersection` of edge `i` of `p1` and edge `j` of `p2`.
fn kitti_segment_cross(p1: &[f32; 8], p2: &[f32; 8], i: usize, j: usize) -> Option<[f32; 2]> {
    let a = [p1[2 * i], p1[2 * i + 1]];
    let b = [p1[2 * ((i + 1) % 4)], p1[2 * ((i + 1) % 4) + 1]];
    let c = [p2[2 * j], p2[2 * j + 1]];
    let d = [p2[2 * ((j + 1) % 4)], p2[2 * ((j + 1) % 4) + 1]];
    let (ba0, ba1) = (b[0] - a[0], b[1] - a[1]);
    let (da0, ca0) = (d[0] - a[0], c[0] - a[0]);
    let (da1, ca1) = (d[1] - a[1], c[1] - a[1]);
    let acd = da1 * ca0 > ca1 * da0;
    let bcd = (d[1] - b[1]) * (c[0] - b[0]) > (c[1] - b[1]) * (d[0] - b[0]);
    if acd != bcd {
        let abc = ca1 * ba0 > ba1 * ca0;
        let abd = da1 * ba0 > ba1 * da0;
        if abc != abd {
            let (dc0, dc1) = (d[0] - c[0], d[1] - c[1]);
            let abba = a[0] * b[1] - b[0] * a[1];
            let cddc = c[0] * d[1] - d[0] * c[1];
            let dh = ba1 * dc0 - ba0 * dc1;
            let dx = abba * dc0 - ba0 * cddc;
            let dy = abba * dc1 - ba1 * cddc;
            return Some([dx / dh, dy / dh]);
        }
    }
    None
}

/// `sort_vertex_in_convex_polygon`: insertion sort by a pseudo-angle about
/// the centroid, in f32.
fn kitti_sort_vertices(pts: &mut [[f32; 2]]) {
    let n = pts.len();
    if n == 0 {
        return;
    }
    let mut center = [0f32; 2];
    for p in pts.iter() {
        center[0] += p[0];
        center[1] += p[1];
    }
    center[0] /= n as f32;
    center[1] /= n as f32;
    let mut vs = Vec::with_capacity(n);
    for p in pts.iter() {
        let mut v = [p[0] - center[0], p[1] - center[1]];
        // math.sqrt in f64, rounded to f32 where it meets the f32 division.
        let d = ((v[0] * v[0] + v[1] * v[1]) as f64).sqrt() as f32;
        v[0] /= d;
        v[1] /= d;
        if v[1] < 0.0 {
            v[0] = -2.0 - v[0];
        }
        vs.push(v[0]);
    }
    for i in 1..n {
        if vs[i - 1] > vs[i] {
            let temp = vs[i];
            let t = pts[i];
            let mut j = i;
            while j > 0 && vs[j - 1] > temp {
                vs[j] = vs[j - 1];
                pts[j] = pts[j - 1];
                j -= 1;
            }
            vs[j] = temp;
            pts[j] = t;
        }
    }
}

/// `trangle_area` (signed, halved) in f32.
fn kitti_triangle(a: [f32; 2], b: [f32; 2], c: [f32; 2]) -> f32 {
    ((a[0] - c[0]) * (b[1] - c[1]) - (a[1] - c[1]) * (b[0] - c[0])) / 2.0
}

/// `inter`: the intersection area of two rotated boxes, as K-Radar's code
/// computes it (f32, its vertex collection order and tolerance).
pub fn kitti_bev_intersection(r1: &[f32; 5], r2: &[f32; 5]) -> f32 {
    let (c1, c2) = (kitti_corners(r1), kitti_corners(r2));
    let mut pts: Vec<[f32; 2]> = Vec::with_capacity(24);
    for i in 0..4 {
        if kitti_point_in_quad(c1[2 * i], c1[2 * i + 1], &c2) {
            pts.push([c1[2 * i], c1[2 * i + 1]]);
        }
        if kitti_point_in_quad(c2[2 * i], c2[2 * i + 1], &c1) {
            pts.push([c2[2 * i], c2[2 * i + 1]]);
        }
    }
    for i in 0..4 {
        for j in 0..4 {
            if let Some(p) = kitti_segment_cross(&c1, &c2, i, j) {
                pts.push(p);
            }
        }
    }
    kitti_sort_vertices(&mut pts);
    let mut area = 0f32;
    for i in 0..pts.len().saturating_sub(2) {
        area += kitti_triangle(pts[0], pts[i + 1], pts[i + 2]).abs();
    }
    area
}

/// K-Radar's BEV IoU of a ground truth and a detection
/// (`devRotateIoUEval(gt, dt, -1)`), in f32, widened as the evaluation does.
pub fn kitti_bev_iou(gt: &Box3d, dt: &Box3d) -> f64 {
    let (r1, r2) = (kitti_rbox(gt), kitti_rbox(dt));
    let inter = kitti_bev_intersection(&r1, &r2);
    let (a1, a2) = (r1[2] * r1[3], r2[2] * r2[3]);
    (inter / (a1 + a2 - inter)) as f64
}

/// K-Radar's 3D IoU (`d3_box_overlap` with the f32 BEV intersection): the
/// vertical extent is `[z - h z_center, z + h (1 - z_center)]` (0.5 in
/// `eval_revised.py`, 1.0 in `eval.py`), the maths in f64, the result stored
/// in f32.
pub fn kitti_3d_iou(gt: &Box3d, dt: &Box3d, z_center: f64) -> f64 {
    let rinc = kitti_bev_intersection(&kitti_rbox(gt), &kitti_rbox(dt));
    // The kernel leaves a non-positive (or NaN) intersection as it is.
    if rinc <= 0.0 || rinc.is_nan() {
        return rinc as f64;
    }
    // boxes = detections, qboxes = ground truths in the kernel.
    let min_z = (dt.z + dt.h * (1.0 - z_center)).min(gt.z + gt.h * (1.0 - z_center));
    let max_z = (dt.z - dt.h * z_center).max(gt.z - gt.h * z_center);
    let iw = min_z - max_z;
    if iw > 0.0 {
        let area1 = dt.l * dt.h * dt.w;
        let area2 = gt.l * gt.h * gt.w;
        let inc = iw * rinc as f64;
        ((inc / (area1 + area2 - inc)) as f32) as f64
    } else {
        0.0
    }
}
