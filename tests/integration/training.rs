//! Training: every op's backward pass against finite differences, the
//! surrogates, BatchNorm in training mode, the three head losses, the target
//! assigner worked by hand, a few steps lowering the loss, determinism over
//! thread counts, the optimiser sidecar round trip, and a saved checkpoint
//! giving the simulator the same head outputs as the training-time forward
//! pass in eval mode.

use std::path::PathBuf;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use spikingrtnh::boxes::{Box3d, ObjClass};
use spikingrtnh::data::points::Points;
use spikingrtnh::detect::anchors::generate_anchors;
use spikingrtnh::detect::coder::encode;
use spikingrtnh::engine::{self, EngineKind, RunOptions};
use spikingrtnh::graph::{NodeId, Projection, SynapticGraph};
use spikingrtnh::model::head_spec::HeadSpec;
use spikingrtnh::model::network::{BoundLayer, Network};
use spikingrtnh::model::topology::{Layer, OpName, Topology};
use spikingrtnh::model::weights;
use spikingrtnh::neuron::Activation;
use spikingrtnh::ops::{self, Grid, Kernel};
use spikingrtnh::pipeline::Plan;
use spikingrtnh::train::assign::{Assigner, Targets};
use spikingrtnh::train::bn::{self, BnState};
use spikingrtnh::train::conv::{active_rows, ConvPlan, Method};
use spikingrtnh::train::data::{make_sample, Sample};
use spikingrtnh::train::loss::{dir_target, head_loss, HeadMaps, LossConfig};
use spikingrtnh::train::optim::AdamW;
use spikingrtnh::train::trainer::initial_tensors;
use spikingrtnh::train::{state, Mode, Surrogate, TrainConfig, Trainer};

fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

fn randv(r: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| r.gen_range(-1.0f32..1.0)).collect()
}

fn dot64(a: &[f32], b: &[f32]) -> f64 {
    a.iter().zip(b).map(|(x, y)| *x as f64 * *y as f64).sum()
}

/// Checks an analytic gradient against a central difference.
fn check(name: &str, analytic: f64, numeric: f64, tol: f64) {
    let scale = analytic.abs().max(numeric.abs()).max(0.1);
    assert!(
        (analytic - numeric).abs() <= tol * scale,
        "{name}: analytic {analytic} vs numeric {numeric}"
    );
}

/// The compiled projection of a one-layer network: `op` with `kernel` from
/// `ci` channels on `in_grid` to `co` channels (the simulator's own tables).
fn projection(op: OpName, kernel: Kernel, ci: usize, co: usize, in_grid: Grid) -> Projection {
    let out_grid = kernel.out_grid(in_grid).expect("valid geometry");
    let mut t = test_topology(false);
    let mut input = t.nodes[0].clone();
    input.out_grid = in_grid;
    input.in_grid = in_grid;
    input.out_channels = ci;
    let layer = Layer {
        name: "layer".into(),
        op,
        inputs: vec![NodeId::INPUT],
        in_channels: ci,
        out_channels: co,
        in_grid,
        out_grid,
        kernel: Some(kernel),
        weight: Some("w".into()),
        bn: None,
        activation: None,
    };
    t.nodes = vec![input, layer];
    let net = Network {
        topology: t,
        layers: vec![
            None,
            Some(BoundLayer {
                weight: vec![0.0; kernel.volume() * ci * co],
                bias: vec![0.0; co],
            }),
        ],
    };
    SynapticGraph::compile(&net).unwrap().projs.remove(0)
}

/// `conv(x) + b`, the bias added last.
fn conv_out(plan: &ConvPlan, p: &Projection, x: &[f32], w: &[f32], b: &[f32]) -> Vec<f32> {
    let co = b.len();
    let mut acc = vec![0.0f32; p.dst_grid.sites() * co];
    plan.forward_add(p, x, &active_rows(x, p.c_in), w, &mut acc);
    for row in acc.chunks_exact_mut(co) {
        for (a, b) in row.iter_mut().zip(b) {
            *a += b;
        }
    }
    acc
}

/// One finite-difference case: op, kernel, c_in, c_out, input grid,
/// sparse (spike) input, seed.
type GradCase = (OpName, Kernel, usize, usize, Grid, bool, u64);

/// Each conv of `cases` checked on L = sum(out * R), with the GEMM kernels,
/// the register kernels of `train::direct` and the shifted-view GEMMs of
/// `train::shifted` (each where it applies; the GEMM path elsewhere).
fn conv_gradchecks(cases: &[GradCase]) {
    for &case in cases {
        for method in [Method::Gemm, Method::Direct, Method::Shifted] {
            conv_gradcheck_with(case, method);
        }
    }
}

fn conv_gradcheck_with(case: GradCase, method: Method) {
    let (op, kernel, ci, co, in_grid, sparse, seed) = case;
    let p = projection(op, kernel, ci, co, in_grid);
    let g = ConvPlan::new(&p).with_method(method);
    let out_grid = p.dst_grid;
    let mut r = rng(seed);
    let mut x = randv(&mut r, in_grid.sites() * ci);
    if sparse {
        // Spike-like input: most rows empty, the rest 0/1.
        for v in x.iter_mut() {
            *v = if r.gen_bool(0.3) { 1.0 } else { 0.0 };
        }
    }
    let mut w = randv(&mut r, g.weight_len());
    let b = randv(&mut r, co);
    let mut rr = randv(&mut r, out_grid.sites() * co);
    // Some output-gradient rows exactly zero, as after a silent neuron.
    for row in rr.chunks_exact_mut(co).step_by(3) {
        row.fill(0.0);
    }
    let act = active_rows(&x, ci);
    let live = active_rows(&rr, co);
    let loss = |x: &[f32], w: &[f32]| dot64(&conv_out(&g, &p, x, w, &b), &rr);
    let mut dw = vec![0.0f32; w.len()];
    g.backward_weight_add(&p, &x, &act, &rr, &live, &mut dw);
    let mut dx = vec![0.0f32; x.len()];
    g.backward_input_add(
        &p,
        &rr,
        &live,
        &w,
        &g.transpose_weight(&w),
        &vec![true; in_grid.sites()],
        &mut dx,
    );
    let eps = 0.1f32;
    // The loss is linear in each argument: central differences are exact up to rounding.
    for i in (0..w.len()).step_by((w.len() / 40).max(1)) {
        let o = w[i];
        w[i] = o + eps;
        let lp = loss(&x, &w);
        w[i] = o - eps;
        let lm = loss(&x, &w);
        w[i] = o;
        check(
            &format!("{method:?} dw[{i}]"),
            dw[i] as f64,
            (lp - lm) / (2.0 * eps as f64),
            1e-3,
        );
    }
    for i in (0..x.len()).step_by((x.len() / 40).max(1)) {
        let o = x[i];
        x[i] = o + eps;
        let lp = loss(&x, &w);
        x[i] = o - eps;
        let lm = loss(&x, &w);
        x[i] = o;
        check(
            &format!("{method:?} dx[{i}]"),
            dx[i] as f64,
            (lp - lm) / (2.0 * eps as f64),
            1e-3,
        );
    }
}

#[test]
fn conv3d_backward_matches_finite_differences() {
    let k = ops::conv3d::kernel(3, 1, 1);
    conv_gradchecks(&[(OpName::Conv3d, k, 3, 5, Grid::new(3, 4, 5), false, 1)]);
}

#[test]
fn conv3d_stride2_backward_matches_finite_differences() {
    let (k, grid) = (ops::conv3d::kernel(3, 2, 1), Grid::new(4, 5, 6));
    conv_gradchecks(&[
        (OpName::Conv3d, k, 4, 3, grid, false, 2),
        (OpName::Conv3d, k, 4, 3, grid, true, 3),
    ]);
}

#[test]
fn to_bev_backward_matches_finite_differences() {
    let k = ops::to_bev::kernel(None, ops::Grid::new(4, 1, 1)).unwrap();
    conv_gradchecks(&[(OpName::ToBev, k, 3, 3, Grid::new(4, 3, 5), false, 4)]);
}

#[test]
fn conv_transpose2d_backward_matches_finite_differences() {
    let (op, k) = (OpName::ConvTranspose2d, ops::conv_transpose2d::kernel);
    conv_gradchecks(&[
        (op, k(3, 1, 1), 3, 4, Grid::new(1, 4, 5), false, 5),
        (op, k(6, 2, 2), 3, 4, Grid::new(1, 3, 4), false, 6),
        (op, k(12, 4, 4), 2, 3, Grid::new(1, 2, 3), true, 7),
    ]);
}

#[test]
fn conv2d_1x1_backward_matches_finite_differences() {
    let k = ops::conv2d::kernel(1, 1, 0);
    conv_gradchecks(&[(OpName::Conv2d, k, 6, 5, Grid::new(1, 3, 4), false, 8)]);
}

#[test]
fn register_kernel_sizes_match_finite_differences() {
    // The channel counts with vector kernels (rows of 8, 16 and 32 lanes;
    // the input-gradient kernels 4x8, 8x8, 8x16 and 16x8).
    let (k3, k3s2) = (ops::conv3d::kernel(3, 1, 1), ops::conv3d::kernel(3, 2, 1));
    let kt6 = ops::conv_transpose2d::kernel(6, 2, 2);
    let (grid, conv3d, convt) = (Grid::new(3, 4, 5), OpName::Conv3d, OpName::ConvTranspose2d);
    conv_gradchecks(&[
        (conv3d, k3, 4, 8, grid, true, 11),
        (conv3d, k3, 8, 8, grid, true, 12),
        (conv3d, k3, 16, 8, grid, false, 13),
        (conv3d, k3s2, 8, 16, Grid::new(4, 5, 6), true, 14),
        (convt, kt6, 8, 32, Grid::new(1, 3, 4), true, 15),
    ]);
}

/// Forward, weight gradient and input gradient of one plan on one input.
fn passes(g: &ConvPlan, p: &Projection, x: &[f32], w: &[f32], rr: &[f32]) -> [Vec<f32>; 3] {
    let (ci, co) = (p.c_in, p.c_out);
    let act = active_rows(x, ci);
    let live = active_rows(rr, co);
    let mut out = vec![0.0f32; p.dst_grid.sites() * co];
    g.forward_add(p, x, &act, w, &mut out);
    let mut dw = vec![0.0f32; w.len()];
    g.backward_weight_add(p, x, &act, rr, &live, &mut dw);
    let need: Vec<bool> = (0..p.src_grid.sites()).map(|s| s % 5 != 2).collect();
    let mut dx = vec![0.0f32; x.len()];
    let wt = g.transpose_weight(w);
    g.backward_input_add(p, rr, &live, w, &wt, &need, &mut dx);
    [out, dw, dx]
}

#[test]
fn register_kernels_equal_the_gemm_path() {
    // Every op and channel count of the tiny model, on sparse spike maps
    // and on dense float maps: the two methods agree to f32 rounding.
    let k3 = ops::conv3d::kernel(3, 1, 1);
    let cases = [
        (OpName::Conv3d, k3, 4, 8, Grid::new(6, 10, 12)),
        (OpName::Conv3d, k3, 8, 8, Grid::new(6, 10, 12)),
        (
            OpName::Conv3d,
            ops::conv3d::kernel(3, 2, 1),
            8,
            16,
            Grid::new(6, 10, 12),
        ),
        (OpName::Conv3d, k3, 16, 16, Grid::new(3, 5, 6)),
        (
            OpName::ToBev,
            ops::to_bev::kernel(None, ops::Grid::new(6, 1, 1)).unwrap(),
            8,
            8,
            Grid::new(6, 10, 12),
        ),
        (
            OpName::ConvTranspose2d,
            ops::conv_transpose2d::kernel(3, 1, 1),
            8,
            32,
            Grid::new(1, 10, 12),
        ),
        (
            OpName::ConvTranspose2d,
            ops::conv_transpose2d::kernel(12, 4, 4),
            32,
            32,
            Grid::new(1, 3, 4),
        ),
        (
            OpName::Conv2d,
            ops::conv2d::kernel(1, 1, 0),
            32,
            28,
            Grid::new(1, 10, 12),
        ),
    ];
    for (n, &(op, kernel, ci, co, grid)) in cases.iter().enumerate() {
        let p = projection(op, kernel, ci, co, grid);
        let plan = ConvPlan::new(&p);
        for sparse in [true, false] {
            let mut r = rng(40 + n as u64);
            let mut x = randv(&mut r, grid.sites() * ci);
            if sparse {
                // Spikes in a fifth of the rows, a third of their channels.
                for row in x.chunks_exact_mut(ci) {
                    let on = r.gen_bool(0.2);
                    for v in row {
                        *v = if on && r.gen_bool(0.33) { 1.0 } else { 0.0 };
                    }
                }
            }
            let w = randv(&mut r, plan.weight_len());
            let mut rr = randv(&mut r, p.dst_grid.sites() * co);
            for row in rr.chunks_exact_mut(co).step_by(4) {
                row.fill(0.0);
            }
            let a = passes(&plan.clone().with_method(Method::Gemm), &p, &x, &w, &rr);
            for other in [Method::Direct, Method::Shifted] {
                let b = passes(&plan.clone().with_method(other), &p, &x, &w, &rr);
                for (name, (u, v)) in ["forward", "dw", "dx"].iter().zip(a.iter().zip(&b)) {
                    let scale = u.iter().fold(1.0f32, |m, x| m.max(x.abs()));
                    for (i, (p, q)) in u.iter().zip(v).enumerate() {
                        assert!(
                            (p - q).abs() <= 1e-5 * scale,
                            "case {n} sparse {sparse} {name}[{i}]: gemm {p} vs {other:?} {q}"
                        );
                    }
                }
            }
        }
    }
}

#[test]
fn conv_forward_matches_a_direct_loop() {
    // Conv3d k3 s2 p1 against the PyTorch definition written out.
    let (ci, co) = (2, 3);
    let gi = Grid::new(3, 4, 5);
    let k = ops::conv3d::kernel(3, 2, 1);
    let p = projection(OpName::Conv3d, k, ci, co, gi);
    let go = p.dst_grid;
    let g = ConvPlan::new(&p);
    let mut r = rng(9);
    let x = randv(&mut r, gi.sites() * ci);
    let w = randv(&mut r, g.weight_len());
    let b = randv(&mut r, co);
    let out = conv_out(&g, &p, &x, &w, &b);
    for o in 0..go.sites() {
        let [oz, oy, ox] = go.coords(o);
        for c in 0..co {
            let mut s = b[c] as f64;
            for kz in 0..3 {
                for ky in 0..3 {
                    for kx in 0..3 {
                        let (iz, iy, ix) = (
                            (oz * 2 + kz) as i64 - 1,
                            (oy * 2 + ky) as i64 - 1,
                            (ox * 2 + kx) as i64 - 1,
                        );
                        if iz < 0 || iy < 0 || ix < 0 || iz >= 3 || iy >= 4 || ix >= 5 {
                            continue;
                        }
                        let si = gi.site(iz as usize, iy as usize, ix as usize);
                        let kk = (kz * 3 + ky) * 3 + kx;
                        for d in 0..ci {
                            s += x[si * ci + d] as f64 * w[(kk * ci + d) * co + c] as f64;
                        }
                    }
                }
            }
            assert!(
                (out[o * co + c] as f64 - s).abs() < 1e-5,
                "site {o} channel {c}"
            );
        }
    }
}

#[test]
fn conv_transpose_forward_matches_a_direct_loop() {
    // ConvTranspose2d k6 s2 p2 (the tiny model's convtrans2d_1) against
    // PyTorch's definition: out[o] += x[i] * w[k] where o = i * s - p + k.
    let (ci, co) = (3, 4);
    let gi = Grid::new(1, 3, 4);
    let k = ops::conv_transpose2d::kernel(6, 2, 2);
    let p = projection(OpName::ConvTranspose2d, k, ci, co, gi);
    let go = p.dst_grid;
    assert_eq!((go.y, go.x), (6, 8));
    let g = ConvPlan::new(&p);
    let mut r = rng(19);
    let x = randv(&mut r, gi.sites() * ci);
    let w = randv(&mut r, g.weight_len());
    let b = randv(&mut r, co);
    let out = conv_out(&g, &p, &x, &w, &b);
    let mut want: Vec<f64> = (0..go.sites() * co).map(|i| b[i % co] as f64).collect();
    for iy in 0..gi.y {
        for ix in 0..gi.x {
            for ky in 0..6 {
                for kx in 0..6 {
                    let (oy, ox) = ((iy * 2 + ky) as i64 - 2, (ix * 2 + kx) as i64 - 2);
                    if oy < 0 || ox < 0 || oy >= go.y as i64 || ox >= go.x as i64 {
                        continue;
                    }
                    let o = go.site(0, oy as usize, ox as usize);
                    let s = gi.site(0, iy, ix);
                    let kk = ky * 6 + kx;
                    for d in 0..ci {
                        for c in 0..co {
                            want[o * co + c] +=
                                x[s * ci + d] as f64 * w[(kk * ci + d) * co + c] as f64;
                        }
                    }
                }
            }
        }
    }
    for (i, (a, e)) in out.iter().zip(&want).enumerate() {
        assert!((*a as f64 - e).abs() < 1e-5, "value {i}: {a} vs {e}");
    }
}

#[test]
fn batchnorm_training_backward_matches_finite_differences() {
    let c = 3;
    let mut r = rng(10);
    let mut xs: Vec<Vec<f32>> = (0..2).map(|_| randv(&mut r, 7 * c)).collect();
    let mut gamma = randv(&mut r, c);
    let mut beta = randv(&mut r, c);
    let rr: Vec<Vec<f32>> = (0..2).map(|_| randv(&mut r, 7 * c)).collect();
    let fresh = || BnState {
        running_mean: vec![0.0; c],
        running_var: vec![1.0; c],
    };
    // L = sum(R * y) + 0.5 sum(y^2): non-linear in y, so the mean terms matter.
    let loss = |xs: &[Vec<f32>], gamma: &[f32], beta: &[f32]| -> f64 {
        let refs: Vec<&[f32]> = xs.iter().map(|v| v.as_slice()).collect();
        let mut st = fresh();
        let (ys, _, _) = bn::forward_train(&refs, c, gamma, beta, 1e-5, 0.1, &mut st, 2, &|y| y);
        ys.iter()
            .zip(&rr)
            .map(|(y, rr)| dot64(y, rr) + 0.5 * dot64(y, y))
            .sum()
    };
    let refs: Vec<&[f32]> = xs.iter().map(|v| v.as_slice()).collect();
    let mut st = fresh();
    let (ys, _, cache) = bn::forward_train(&refs, c, &gamma, &beta, 1e-5, 0.1, &mut st, 2, &|y| y);
    let gs: Vec<Vec<f32>> = ys
        .iter()
        .zip(&rr)
        .map(|(y, rr)| y.iter().zip(rr).map(|(a, b)| a + b).collect())
        .collect();
    let (mut dg, mut db) = (vec![0.0f32; c], vec![0.0f32; c]);
    let mut dx = gs.clone();
    bn::backward_train(&mut dx, None, &cache, c, &gamma, &mut dg, &mut db, 2);
    let eps = 1e-3f32;
    for b in 0..2 {
        for i in 0..7 * c {
            let o = xs[b][i];
            xs[b][i] = o + eps;
            let lp = loss(&xs, &gamma, &beta);
            xs[b][i] = o - eps;
            let lm = loss(&xs, &gamma, &beta);
            xs[b][i] = o;
            check(
                &format!("dx[{b}][{i}]"),
                dx[b][i] as f64,
                (lp - lm) / (2.0 * eps as f64),
                2e-2,
            );
        }
    }
    for ch in 0..c {
        let o = gamma[ch];
        gamma[ch] = o + eps;
        let lp = loss(&xs, &gamma, &beta);
        gamma[ch] = o - eps;
        let lm = loss(&xs, &gamma, &beta);
        gamma[ch] = o;
        check(
            "dgamma",
            dg[ch] as f64,
            (lp - lm) / (2.0 * eps as f64),
            2e-2,
        );
        let o = beta[ch];
        beta[ch] = o + eps;
        let lp = loss(&xs, &gamma, &beta);
        beta[ch] = o - eps;
        let lm = loss(&xs, &gamma, &beta);
        beta[ch] = o;
        check("dbeta", db[ch] as f64, (lp - lm) / (2.0 * eps as f64), 2e-2);
    }
    // Running statistics: momentum 0.1 towards the batch mean and unbiased variance.
    let n = 14.0f64;
    let vals: Vec<f64> = xs
        .iter()
        .flat_map(|x| x.chunks(c).map(|r| r[0] as f64))
        .collect();
    let mean = vals.iter().sum::<f64>() / n;
    let var = vals.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1.0);
    assert!((st.running_mean[0] as f64 - 0.1 * mean).abs() < 1e-6);
    assert!((st.running_var[0] as f64 - (0.9 + 0.1 * var)).abs() < 1e-5);
}

#[test]
fn surrogates_are_the_derivatives_of_their_functions() {
    let forms = [
        Surrogate::ClampTanh {
            temp: 5.0,
            v_th: 1.0,
        },
        Surrogate::Tanh { beta: 5.0 },
    ];
    for s in forms {
        for i in 0..40 {
            let u = -0.43 + i as f64 * 0.047;
            let h = 1e-5;
            let num = (s.value(u + h, 0.5) - s.value(u - h, 0.5)) / (2.0 * h);
            check(
                &format!("{s:?} at {u}"),
                s.grad(u as f32, 0.5) as f64,
                num,
                1e-3,
            );
        }
    }
    // The authors' form peaks at the forward threshold and vanishes outside [0, 1].
    let ct = Surrogate::ClampTanh {
        temp: 5.0,
        v_th: 1.0,
    };
    assert!(ct.grad(0.5, 0.5) > ct.grad(0.3, 0.5) && ct.grad(0.5, 0.5) > ct.grad(0.7, 0.5));
    assert_eq!(ct.grad(-0.01, 0.5), 0.0);
    assert_eq!(ct.grad(1.01, 0.5), 0.0);
    let peak = 5.0 / (2.0 * (2.5f32).tanh());
    assert!((ct.grad(0.5, 0.5) - peak).abs() < 1e-5);
}

fn small_head() -> (HeadSpec, spikingrtnh::detect::anchors::AnchorGrid) {
    let spec = HeadSpec::kradar_wide();
    let anchors = generate_anchors(&spec, 3, 4, [0.0, -4.0, -2.0, 12.0, 4.0, 7.6]).unwrap();
    (spec, anchors)
}

#[test]
fn head_losses_backward_match_finite_differences() {
    let (_, anchors) = small_head();
    let na = anchors.anchors.len();
    let mut r = rng(11);
    let mut labels: Vec<i32> = (0..na).map(|_| r.gen_range(-1..3)).collect();
    labels[0] = 1;
    let boxes: Vec<[f64; 7]> = (0..na)
        .map(|_| {
            std::array::from_fn(|j| {
                if j == 6 {
                    r.gen_range(-3.0..3.0)
                } else {
                    r.gen_range(-0.5..0.5)
                }
            })
        })
        .collect();
    let targets = vec![Targets { labels, boxes }];
    let mut cls = randv(&mut r, na * 2);
    let mut bx = randv(&mut r, na * 7);
    let mut dir = randv(&mut r, na * 2);
    let cfg = LossConfig::default();
    let total = |cls: &[f32], bx: &[f32], dir: &[f32]| {
        let m = [HeadMaps { cls, box_: bx, dir }];
        head_loss(&m, &targets, &anchors, &cfg, 2).0.total()
    };
    let m = [HeadMaps {
        cls: &cls,
        box_: &bx,
        dir: &dir,
    }];
    let (parts, grads) = head_loss(&m, &targets, &anchors, &cfg, 2);
    assert!(parts.cls > 0.0 && parts.loc > 0.0 && parts.dir > 0.0);
    let eps = 1e-3f32;
    macro_rules! fd {
        ($v:ident, $g:expr, $name:expr) => {
            for i in 0..$v.len() {
                let o = $v[i];
                $v[i] = o + eps;
                let lp = total(&cls, &bx, &dir);
                $v[i] = o - eps;
                let lm = total(&cls, &bx, &dir);
                $v[i] = o;
                check(
                    &format!("{}[{i}]", $name),
                    $g[i] as f64,
                    (lp - lm) / (2.0 * eps as f64),
                    2e-2,
                );
            }
        };
    }
    fd!(cls, grads[0].cls, "cls");
    fd!(bx, grads[0].box_, "box");
    fd!(dir, grads[0].dir, "dir");
}

#[test]
fn head_losses_match_hand_values() {
    let (_, anchors) = small_head();
    let na = anchors.anchors.len();
    // One positive (anchor 0, Sedan), one background (anchor 1), the rest ignored.
    let mut labels = vec![-1; na];
    labels[0] = 1;
    labels[1] = 0;
    let mut boxes = vec![[0.0; 7]; na];
    boxes[0] = [0.05, 0.0, 0.0, 0.0, 0.0, 0.0, 0.3];
    let t = vec![Targets { labels, boxes }];
    let cls = vec![0.0f32; na * 2];
    let bx = vec![0.0f32; na * 7];
    let dir = vec![0.0f32; na * 2];
    let m = [HeadMaps {
        cls: &cls,
        box_: &bx,
        dir: &dir,
    }];
    let (p, _) = head_loss(&m, &t, &anchors, &LossConfig::default(), 1);
    let ln2 = 2f64.ln();
    // Focal at logit 0: positive target 0.25 * 0.25 * ln2; each negative 0.75 * 0.25 * ln2.
    let cls_expect = 0.25 * 0.25 * ln2 + 3.0 * 0.75 * 0.25 * ln2;
    assert!((p.cls - cls_expect).abs() < 1e-9, "{}", p.cls);
    // Smooth-L1 (beta 1/9): |0.05| < beta, sin(0 - 0.3) beyond it; weight 2.
    let b = 1.0 / 9.0;
    let loc_expect = 2.0 * (0.5 * 0.05 * 0.05 / b + (0.3f64.sin() - 0.5 * b));
    assert!((p.loc - loc_expect).abs() < 1e-9, "{}", p.loc);
    assert!((p.dir - 0.2 * ln2).abs() < 1e-9);
    // Direction bins start at the offset: [0.785, 0.785 + pi) is bin 0. The
    // authors' configs write the offset as the literal 0.78539, not pi / 4.
    let offset = spikingrtnh::model::head_spec::AUTHORS_DIR_OFFSET;
    assert_eq!(dir_target(1.0, 0.0, offset, 2), 0);
    assert_eq!(dir_target(0.3, 0.0, offset, 2), 1);
    assert_eq!(dir_target(std::f64::consts::PI + 1.0, 0.0, offset, 2), 1);
    assert_eq!(dir_target(-0.5, 1.57, offset, 2), 0);
}

fn sedan(x: f64, y: f64, yaw: f64) -> Box3d {
    Box3d {
        class: ObjClass::Sedan,
        x,
        y,
        z: 0.0,
        l: 4.2,
        w: 2.1,
        h: 2.0,
        yaw,
    }
}

#[test]
fn assigner_follows_openpcdet_rules() {
    let (spec, anchors) = small_head();
    let a = Assigner::new(&spec, anchors.clone()).unwrap();
    // A Sedan exactly on the anchor at cell (1, 1), rotation 0 (x = 4, y = 0).
    let gt = sedan(4.0, 0.0, 0.0);
    let t = a.assign(&[gt]);
    let on = anchors.index(1, 1, 0, 0);
    assert_eq!(t.labels[on], 1);
    assert_eq!(t.boxes[on], encode(&gt, &anchors.anchors[on]));
    // The rotated anchor of the same cell: IoU (2.1*2.1)/(2*4.2*2.1 - 2.1^2) = 1/3, ignored.
    assert_eq!(t.labels[anchors.index(1, 1, 0, 1)], -1);
    // Far anchors are background; Bus anchors with no Bus ground truth are all background.
    assert_eq!(t.labels[anchors.index(0, 3, 0, 0)], 0);
    for iy in 0..3 {
        for ix in 0..4 {
            for r in 0..2 {
                assert_eq!(t.labels[anchors.index(iy, ix, 1, r)], 0);
            }
        }
    }
    assert_eq!(t.positives(), 1);
    // A ground truth overlapping its best anchor below the match threshold
    // is still force-matched to it.
    let off = sedan(5.6, 1.1, 0.0);
    let t = a.assign(&[off]);
    let pos: Vec<usize> = (0..t.labels.len()).filter(|&i| t.labels[i] > 0).collect();
    assert_eq!(pos.len(), 1, "one forced positive");
    let iou = spikingrtnh::detect::iou::nearest_bev_iou(&off, &anchors.anchors[pos[0]]);
    assert!(iou < 0.5 && iou > 0.0, "forced match has IoU {iou}");
    for (i, an) in anchors.anchors.iter().enumerate() {
        if an.class == ObjClass::Sedan {
            assert!(
                spikingrtnh::detect::iou::nearest_bev_iou(&off, an) <= iou + 1e-12,
                "anchor {i}"
            );
        }
    }
}

/// A small variant of the tiny model: grid 4 x 8 x 16, channels 8 / 6 / 8, BEV 8.
fn test_model_text() -> String {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models/spikingrtnh-tiny.toml");
    std::fs::read_to_string(p)
        .unwrap()
        .replace("roi_x = [0.0, 64.0]", "roi_x = [0.0, 12.8]")
        .replace("roi_y = [-16.0, 16.0]", "roi_y = [-3.2, 3.2]")
        .replace("roi_z = [-2.0, 7.6]", "roi_z = [-2.0, 1.2]")
        .replace("out_channels = 16", "out_channels = 6")
        .replace("out_channels = 32", "out_channels = 8")
}

fn test_topology(ann: bool) -> Topology {
    let t = Topology::from_toml(&test_model_text(), "test-tiny").unwrap();
    if ann {
        t.with_activation(Activation::Relu)
    } else {
        t
    }
}

/// Points around the box centres plus clutter; boxes as ground truth.
fn synthetic_sample(t: &Topology, seed: u64) -> Sample {
    let mut r = rng(seed);
    let mut boxes = Vec::new();
    let mut data = Vec::new();
    for _ in 0..2 {
        let b = sedan(
            r.gen_range(3.0..10.0),
            r.gen_range(-1.5..1.5),
            if r.gen_bool(0.5) { 0.0 } else { 1.57 },
        );
        for _ in 0..25 {
            data.extend_from_slice(&[
                (b.x + r.gen_range(-1.5..1.5)) as f32,
                (b.y + r.gen_range(-0.8..0.8)) as f32,
                r.gen_range(-1.5f32..0.5),
                r.gen_range(0.5f32..2.0),
            ]);
        }
        boxes.push(b);
    }
    for _ in 0..20 {
        data.extend_from_slice(&[
            r.gen_range(0.1f32..12.7),
            r.gen_range(-3.1f32..3.1),
            r.gen_range(-1.9f32..1.1),
            r.gen_range(0.0f32..0.5),
        ]);
    }
    make_sample(&t.geometry, Points { cols: 4, data }, boxes, false, "test").unwrap()
}

fn cfg(threads: usize) -> TrainConfig {
    TrainConfig {
        batch: 2,
        threads,
        seed: 3,
        ..TrainConfig::default()
    }
}

#[test]
fn a_few_steps_lower_the_loss() {
    for ann in [false, true] {
        let t = test_topology(ann);
        let samples: Vec<Sample> = (0..2).map(|i| synthetic_sample(&t, 100 + i)).collect();
        let refs: Vec<&Sample> = samples.iter().collect();
        let mut tr = Trainer::new(t.clone(), &initial_tensors(&t, 5), cfg(2)).unwrap();
        let first = tr.step(&refs, 1e-3).unwrap().total();
        let mut last = first;
        for _ in 0..12 {
            last = tr.step(&refs, 1e-3).unwrap().total();
        }
        assert!(last < 0.8 * first, "ann {ann}: loss {first} -> {last}");
    }
}

#[test]
fn training_is_deterministic_across_thread_counts() {
    let t = test_topology(false);
    let samples: Vec<Sample> = (0..3).map(|i| synthetic_sample(&t, 200 + i)).collect();
    let refs: Vec<&Sample> = samples.iter().collect();
    let run = |threads| {
        let mut tr = Trainer::new(t.clone(), &initial_tensors(&t, 1), cfg(threads)).unwrap();
        for _ in 0..3 {
            tr.step(&refs, 1e-3).unwrap();
        }
        tr.net.to_tensors()
    };
    assert_eq!(run(1), run(2));
}

#[test]
fn saved_checkpoint_gives_the_simulator_the_training_forward_in_eval_mode() {
    // Eval mode folds BatchNorm with the simulator's fold and adds the bias
    // last, so only the order of f32 additions differs (GEMM blocks against
    // the canonical order): measured 0 (SNN) and 7.5e-7 (ANN) on this case.
    const TOL: f32 = 1e-5;
    let dir = tempfile::tempdir().unwrap();
    for ann in [false, true] {
        let t = test_topology(ann);
        let samples: Vec<Sample> = (0..2).map(|i| synthetic_sample(&t, 300 + i)).collect();
        let refs: Vec<&Sample> = samples.iter().collect();
        let mut tr = Trainer::new(t.clone(), &initial_tensors(&t, 2), cfg(2)).unwrap();
        for _ in 0..3 {
            tr.step(&refs, 1e-3).unwrap();
        }
        let path = dir.path().join(format!("w-{ann}.safetensors"));
        weights::save(&path, &tr.net.topology, &tr.net.to_tensors()).unwrap();
        let model = dir.path().join("m.toml");
        // Plan::load reads the model from a file.
        std::fs::write(&model, test_model_text()).unwrap();
        let plan = Plan::load(&model, &path, ann).unwrap();
        let fwd = tr.net.forward(&[&samples[0].voxels], Mode::Eval).unwrap();
        let mine = tr.net.head_output(&fwd, 0);
        let sim = engine::run(
            &plan.graph,
            &[samples[0].voxels.clone()],
            EngineKind::Dense,
            RunOptions::default(),
        )
        .unwrap()
        .head;
        assert_eq!((sim.y, sim.x), (mine.y, mine.x));
        let mut nonzero_spikes = false;
        let mut worst = 0.0f32;
        for m in &mine.maps {
            let s = sim.map(&m.name).expect("same readout names");
            assert_eq!(s.data.len(), m.data.len());
            // Relative per value; values near 0 are compared on 1e-2 (f32
            // sums of ~100 terms of unit size round at ~1e-6).
            for (a, b) in m.data.iter().zip(&s.data) {
                let r = (a - b).abs() / a.abs().max(b.abs()).max(1e-2);
                worst = worst.max(r);
                assert!(r <= TOL, "ann {ann} {}: {a} vs {b}", m.name);
            }
            nonzero_spikes |= m.data.iter().any(|&v| v != m.data[0]);
        }
        assert!(nonzero_spikes, "the head output must depend on the input");
        eprintln!("ann {ann}: worst relative difference {worst:e}");
    }
}

#[test]
fn optimiser_sidecar_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("w.safetensors");
    let params = vec![vec![1.0f32, 2.0], vec![3.0]];
    let mut opt = AdamW::new(&params, 0.01);
    let mut ps = params.clone();
    opt.step(&mut ps, &[vec![0.5, -0.5], vec![1.0]], 1e-3);
    let names = vec!["a".to_string(), "b".to_string()];
    let side = state::sidecar_path(&p);
    state::save(&side, &names, &opt, state::Progress { epoch: 3, seed: 7 }).unwrap();
    let mut back = AdamW::new(&params, 0.01);
    let prog = state::load(&side, &names, &mut back).unwrap();
    assert_eq!(prog, state::Progress { epoch: 3, seed: 7 });
    assert_eq!(back, opt);
    // AdamW's first step moves each parameter by about lr against its gradient sign.
    assert!((ps[0][0] - (1.0 - 1e-3 * 0.01 - 1e-3)).abs() < 1e-6);
    assert!((ps[0][1] - (2.0 - 2e-3 * 0.01 + 1e-3)).abs() < 1e-6);
}

#[test]
fn whole_ann_backward_matches_finite_differences() {
    // Composition check: head convs, concat, transposed convs, toBEV, BN and
    // ReLU chained, in training mode. ReLU kinks make single entries noisy,
    // so a few parameters of each kind are checked with a loose tolerance.
    let t = test_topology(true);
    let samples: Vec<Sample> = (0..2).map(|i| synthetic_sample(&t, 400 + i)).collect();
    let refs: Vec<&Sample> = samples.iter().collect();
    let mut tr = Trainer::new(t.clone(), &initial_tensors(&t, 4), cfg(1)).unwrap();
    // A few steps first, so the box and direction heads carry gradient too.
    for _ in 0..3 {
        tr.step(&refs, 1e-2).unwrap();
    }
    let (_, fwd, targets) = tr.loss(&refs, Mode::Train).unwrap();
    let idx = |n: &str| tr.net.topology.node(n).unwrap().index();
    let (c, bx, d) = (idx("conv_cls"), idx("conv_box"), idx("conv_dir_cls"));
    let maps: Vec<HeadMaps> = (0..2)
        .map(|b| HeadMaps {
            cls: &fwd.nodes[c].out[b],
            box_: &fwd.nodes[bx].out[b],
            dir: &fwd.nodes[d].out[b],
        })
        .collect();
    let (_, hg) = head_loss(&maps, &targets, &tr.assigner.anchors, &tr.cfg.loss, 2);
    let rg = vec![
        (c, hg.iter().map(|g| g.cls.clone()).collect()),
        (bx, hg.iter().map(|g| g.box_.clone()).collect()),
        (d, hg.iter().map(|g| g.dir.clone()).collect()),
    ];
    let grads = tr.net.backward(&fwd, rg).unwrap();
    drop(fwd);
    let names = tr.net.param_names.clone();
    let mut checked = 0;
    for (pi, name) in names.iter().enumerate() {
        let wanted = [
            "conv_cls.conv.weight",
            "conv_box.conv.bias",
            "bnt1.bn1.weight",
            "bnBEV_2.bn1.bias",
            "conv2_1.conv.weight",
            "bn0_0.bn1.weight",
        ];
        if !wanted.iter().any(|w| name.ends_with(w)) {
            continue;
        }
        let n = tr.net.params[pi].len();
        let mut r = rng(pi as u64);
        for _ in 0..3 {
            let i = r.gen_range(0..n);
            let o = tr.net.params[pi][i];
            let eps = 1e-2f32 * o.abs().max(0.5);
            let at = |v: f32, tr: &mut Trainer| {
                tr.net.params[pi][i] = v;
                tr.loss(&refs, Mode::Train).unwrap().0.total()
            };
            let lp = at(o + eps, &mut tr);
            let lm = at(o - eps, &mut tr);
            tr.net.params[pi][i] = o;
            let num = (lp - lm) / (2.0 * eps as f64);
            let ana = grads[pi][i] as f64;
            let scale = num.abs().max(ana.abs()).max(1e-3);
            assert!(
                (num - ana).abs() <= 0.1 * scale,
                "{name}[{i}]: analytic {ana} vs numeric {num}"
            );
            checked += 1;
        }
    }
    assert_eq!(checked, 18);
}

#[test]
fn resuming_from_an_epoch_checkpoint_repeats_the_run() {
    use spikingrtnh::data::layout::{load_split, Layout};
    use spikingrtnh::data::roi::Roi;
    use spikingrtnh::data::synth::SynthConfig;
    use spikingrtnh::data::writer::{write_dataset, DatasetOptions};
    use spikingrtnh::train::trainer;

    let dir = tempfile::tempdir().unwrap();
    let data = dir.path().join("data");
    let opts = DatasetOptions {
        out: data.clone(),
        frames: 4,
        test_fraction: 0.0,
        threads: 1,
        frames_per_seq: 50,
    };
    write_dataset(&SynthConfig::with_seed(5), &opts, &|| {}).unwrap();
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models/spikingrtnh-tiny.toml");
    let t = Topology::from_file(&p).unwrap();
    let frames = load_split(&Layout::synth(&data), "train", &Roi::of(&t.geometry)).unwrap();
    assert!(!frames.is_empty());
    let c = TrainConfig {
        epochs: 2,
        batch: 2,
        threads: 2,
        seed: 9,
        ..TrainConfig::default()
    };
    let straight = dir.path().join("a.safetensors");
    let mut tr = Trainer::new(t.clone(), &initial_tensors(&t, 9), c).unwrap();
    trainer::run(&mut tr, &frames, &straight, 0, &mut |_, _| {}).unwrap();
    let want = tr.net.to_tensors();
    // One epoch, then a fresh trainer resumed from the checkpoint and its sidecar.
    let split = dir.path().join("b.safetensors");
    let mut tr = Trainer::new(
        t.clone(),
        &initial_tensors(&t, 9),
        TrainConfig { epochs: 1, ..c },
    )
    .unwrap();
    trainer::run(&mut tr, &frames, &split, 0, &mut |_, _| {}).unwrap();
    let map = weights::load(&split, &t).unwrap();
    let mut tr = Trainer::new(t.clone(), &map, c).unwrap();
    let prog = state::load(
        &state::sidecar_path(&split),
        &tr.net.param_names.clone(),
        &mut tr.opt,
    )
    .unwrap();
    assert_eq!(prog.epoch, 1);
    trainer::run(&mut tr, &frames, &split, prog.epoch, &mut |_, _| {}).unwrap();
    assert_eq!(tr.net.to_tensors(), want);
    // The loss log holds one row per step of both epochs.
    let log = std::fs::read_to_string(trainer::loss_log_path(&split)).unwrap();
    assert_eq!(log.lines().count(), 1 + 2 * frames.len().div_ceil(2));
}
