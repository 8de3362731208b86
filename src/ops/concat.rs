//! Channel concatenation of maps on the same grid.
//!
//! Shape contract: inputs C_1 x G, ..., C_n x G on one grid G; output
//! (C_1 + ... + C_n) x G, input i's channels at offset C_1 + ... + C_{i-1}.
//! It holds no weights and no neurons: the synaptic graph compiles it away
//! into one projection per input, each reading its slice of the consumer's
//! weights.

/// Channel offset of each input, and the total channel count.
pub fn offsets(channels: &[usize]) -> (Vec<usize>, usize) {
    let mut off = Vec::with_capacity(channels.len());
    let mut total = 0;
    for &c in channels {
        off.push(total);
        total += c;
    }
    (off, total)
}
