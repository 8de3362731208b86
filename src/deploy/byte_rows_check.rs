//! Test support shared by the byte-mantissa accumulations (`dot4`, `pairs`):
//! the plain reference they are compared with, and the checks of what their
//! constructors refuse.
//!
//! Shape contract: `m` is a projection's mantissas `[offset][c_in][c_out]`;
//! `chans` the spiking presynaptic channels of one site, ascending; `size`
//! the destination channel group's size. The reference adds the rows of
//! offset `k` one by one, `m << 7` with wrapping, from currents near the
//! i32 limits, and counts the non-zero weights per group.

use super::dot4::Groups;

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
