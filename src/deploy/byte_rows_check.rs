//! Test support shared by the byte-mantissa accumulations (`dot4`, `rows8`):
//! the plain reference they are compared with, the random cases that drive
//! both, and the checks of what their constructors refuse.
//!
//! Shape contract: `m` is a projection's mantissas `[offset][c_in][c_out]`;
//! `chans` the spiking presynaptic channels of one site, ascending; `size`
//! the destination channel group's size. The reference adds the rows of
//! offset `k` one by one, `m << 7` with wrapping, from currents near the
//! i32 limits, and counts the non-zero weights per group.

use super::dot4::{Groups, Tally};

/// The starting currents (near both i32 limits, so sums wrap), the currents
/// after adding `chans`' rows of offset `k` one by one, and the stored
/// synapses met per destination group.
pub(super) fn rows_added_one_by_one(
    m: &[i16],
    k: usize,
    c_in: usize,
    c_out: usize,
    size: usize,
    chans: &[u32],
) -> (Vec<i32>, Vec<i32>, Vec<u64>) {
    let start: Vec<i32> = (0..c_out)
        .map(|i| if i % 2 == 0 { i32::MAX - 3 } else { i32::MIN + 2 } - i as i32)
        .collect();
    let mut want = start.clone();
    let mut ops = vec![0u64; c_out.div_ceil(size)];
    for &ci in chans {
        for (co, a) in want.iter_mut().enumerate() {
            let x = m[(k * c_in + ci as usize) * c_out + co];
            *a = a.wrapping_add((x as i32) << 7);
            ops[co / size] += (x != 0) as u64;
        }
    }
    (start, want, ops)
}

/// What every byte form must refuse or accept: mantissas outside a signed
/// byte are refused, and so are 128 zeros in one group (the tally's byte
/// would overflow); -128 and 127 and 127 zeros are kept, with the shift
/// given. `new` builds the form and returns its shift.
pub(super) fn check_refusals(new: impl Fn(&[i16], u32, usize, usize, Groups) -> Option<u32>) {
    let one = Groups { groups: 1, size: 2 };
    assert!(new(&[128, 2], 0, 1, 2, one).is_none());
    assert!(new(&[-129, 2], 0, 1, 2, one).is_none());
    assert_eq!(new(&[-128, 127], 3, 1, 2, one), Some(3));
    let zeros = Groups {
        groups: 1,
        size: 128,
    };
    assert!(new(&[0; 128], 0, 1, 128, zeros).is_none());
    assert!(new(&[0; 127], 0, 1, 127, zeros).is_some());
}

/// `(c_in, c_out, group size)` cases that every byte form runs: a single
/// channel, odd channel counts, 16-lane tails, partial last groups.
pub(super) const CASES: [(usize, usize, usize); 6] = [
    (1, 1, 1),
    (3, 5, 2),
    (8, 16, 16),
    (13, 64, 5),
    (64, 80, 32),
    (130, 128, 4),
];

/// Random byte mantissas: a quarter zero, an eighth each at -128 and 127,
/// the rest uniform over a signed byte.
fn mantissa(rng: &mut rand_chacha::ChaCha8Rng) -> i16 {
    use rand::Rng;
    match rng.gen_range(0..8) {
        0 | 1 => 0,
        2 => -128,
        3 => 127,
        _ => rng.gen_range(-128i16..128),
    }
}

/// Compares a byte form with [`rows_added_one_by_one`] on random cases:
/// for each `(c_in, c_out, group size)` of `cases`, mantissas of two kernel
/// offsets (shift 7) are built into a form by `build`, and then `trials`
/// spike sets (every channel, none, or a random third) of one site go
/// through `run`, which adds offset `k`'s rows into the currents it is
/// given and returns its tally (`dot4::Tally`). Currents and the tally's
/// synaptic ops per group must equal the reference's.
pub(super) fn check_against_rows<F>(
    seed: u64,
    cases: &[(usize, usize, usize)],
    trials: usize,
    build: impl Fn(&[i16], usize, usize, Groups) -> F,
    run: impl Fn(&F, usize, &super::sim::SpikeList, &mut [i32]) -> Vec<i32>,
) {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    for &(c_in, c_out, size) in cases {
        let gr = Groups {
            groups: c_out.div_ceil(size),
            size,
        };
        let m: Vec<i16> = (0..2 * c_in * c_out).map(|_| mantissa(&mut rng)).collect();
        let form = build(&m, c_in, c_out, gr);
        for trial in 0..trials {
            let k = trial % 2;
            let chans: Vec<u32> = (0..c_in as u32)
                .filter(|_| match trial % 4 {
                    0 => true,
                    1 => false,
                    _ => rng.gen_range(0..3) == 0,
                })
                .collect();
            let sp = super::sim::SpikeList::new(
                chans
                    .iter()
                    .map(|&ci| crate::engine::pack(5, ci as usize))
                    .collect(),
            );
            let (mut got, want, want_ops) = rows_added_one_by_one(&m, k, c_in, c_out, size, &chans);
            let tally = run(&form, k, &sp, &mut got);
            let ops: Vec<u64> = (0..gr.groups)
                .map(|g| Tally::ops(&tally, g, gr, c_out))
                .collect();
            assert_eq!(got, want, "c_in {c_in}, c_out {c_out}, spikes {chans:?}");
            assert_eq!(
                ops, want_ops,
                "c_in {c_in}, c_out {c_out}, spikes {chans:?}"
            );
        }
    }
}
