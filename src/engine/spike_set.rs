//! One population's spikes of one step as a set of neurons, one bit each.
//!
//! Contract: bit `site * channels + channel` is set when that neuron spiked,
//! for a population of `neurons` neurons with `channels` channels per site.
//! A step without spikes holds no words, so equal sets (`==`) are equal
//! spike lists, and `to_packed` gives the packed list (`pack`) back in the
//! canonical (site, channel) order. A deployment keeps its two runs' spikes
//! in this form for the fidelity comparison: a bit a neuron instead of the
//! 8 bytes a spike of a packed list.

use super::{pack, unpack};

#[derive(Debug, Clone, Default)]
pub struct SpikeSet {
    channels: usize,
    words: Vec<u64>,
    len: u64,
}

/// Equal spikes: every empty set (a step that a run never filled in
/// included) equals every other.
impl PartialEq for SpikeSet {
    fn eq(&self, other: &SpikeSet) -> bool {
        self.len == other.len
            && (self.len == 0 || (self.channels == other.channels && self.words == other.words))
    }
}

impl Eq for SpikeSet {}

impl SpikeSet {
    /// The set of `spikes` (packed, each inside the population).
    ///
    /// # Panics
    /// If a spike's neuron lies outside the `neurons` of the population: the
    /// lists come from the runs, which never emit such a spike.
    pub fn from_packed(spikes: &[u64], channels: usize, neurons: usize) -> SpikeSet {
        let mut s = SpikeSet::with_room(channels, neurons, spikes.len());
        for &k in spikes {
            let (site, ch) = unpack(k);
            s.insert(site, ch, neurons);
        }
        s
    }

    /// `from_packed` on up to `threads` threads, each setting the words of
    /// one range of neurons (the same set).
    pub fn from_packed_on(
        spikes: &[u64],
        channels: usize,
        neurons: usize,
        threads: usize,
    ) -> SpikeSet {
        // Below this many spikes a thread costs more than the work.
        const PAR: usize = 1 << 16;
        if threads <= 1 || spikes.len() < PAR {
            return SpikeSet::from_packed(spikes, channels, neurons);
        }
        let mut s = SpikeSet::with_room(channels, neurons, spikes.len());
        let per = s.words.len().div_ceil(threads).max(1);
        // The spikes ascend by neuron, so each range of words owns a range of spikes.
        let neuron = |k: u64| {
            let (site, ch) = unpack(k);
            site * channels + ch
        };
        let mut parts = Vec::new();
        let mut rest = spikes;
        for (i, words) in s.words.chunks_mut(per).enumerate() {
            let end = (i + 1) * per * 64;
            let n = rest.partition_point(|&k| neuron(k) < end);
            parts.push((i * per * 64, words, &rest[..n]));
            rest = &rest[n..];
        }
        assert!(rest.is_empty(), "spike outside the population");
        let lens = crate::par::map_parts(threads, parts, |(first, words, part)| {
            let mut len = 0u64;
            for &k in part {
                let (site, ch) = unpack(k);
                assert!(ch < channels, "spike outside the population");
                len += set(words, site * channels + ch - first);
            }
            len
        });
        s.len = lens.iter().sum();
        s
    }

    /// The set of the spiking channels `chans` of each `(site, chans)`;
    /// `count` is the number of spikes in all (so that a step without any
    /// allocates nothing).
    pub fn from_sites<'a>(
        channels: usize,
        neurons: usize,
        count: usize,
        sites: impl IntoIterator<Item = (usize, &'a [u32])>,
    ) -> SpikeSet {
        let mut s = SpikeSet::with_room(channels, neurons, count);
        for (site, chans) in sites {
            for &ch in chans {
                s.insert(site, ch as usize, neurons);
            }
        }
        s
    }

    fn with_room(channels: usize, neurons: usize, count: usize) -> SpikeSet {
        let words = if count == 0 {
            Vec::new()
        } else {
            vec![0u64; neurons.div_ceil(64)]
        };
        SpikeSet {
            channels,
            words,
            len: 0,
        }
    }

    #[inline(always)]
    fn insert(&mut self, site: usize, ch: usize, neurons: usize) {
        let i = site * self.channels + ch;
        assert!(
            ch < self.channels && i < neurons,
            "spike outside the population"
        );
        self.len += set(&mut self.words, i);
    }

    /// Spikes in the set.
    pub fn len(&self) -> u64 {
        self.len
    }

    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Spikes in both sets (of the same population).
    pub fn common(&self, other: &SpikeSet) -> u64 {
        self.words
            .iter()
            .zip(&other.words)
            .map(|(a, b)| u64::from((a & b).count_ones()))
            .sum()
    }

    /// The spikes as the packed, ascending list.
    pub fn to_packed(&self) -> Vec<u64> {
        let mut out = Vec::with_capacity(self.len as usize);
        for (w, &word) in self.words.iter().enumerate() {
            let mut bits = word;
            while bits != 0 {
                let i = w * 64 + bits.trailing_zeros() as usize;
                out.push(pack(i / self.channels, i % self.channels));
                bits &= bits - 1;
            }
        }
        out
    }
}

/// Sets bit `i` of `words`; 1 if it was not set before.
#[inline(always)]
fn set(words: &mut [u64], i: usize) -> u64 {
    let (w, bit) = (&mut words[i / 64], 1u64 << (i % 64));
    let new = u64::from(*w & bit == 0);
    *w |= bit;
    new
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_set_gives_its_list_back_and_counts_the_common_spikes() {
        // 3 channels, 50 sites: neurons straddle several words.
        let (c, n) = (3, 150);
        let a: Vec<u64> = [(0, 0), (0, 2), (21, 1), (21, 2), (49, 2)]
            .iter()
            .map(|&(s, ch)| pack(s, ch))
            .collect();
        let b: Vec<u64> = [(0, 2), (1, 0), (21, 2), (49, 1)]
            .iter()
            .map(|&(s, ch)| pack(s, ch))
            .collect();
        let (sa, sb) = (
            SpikeSet::from_packed(&a, c, n),
            SpikeSet::from_packed(&b, c, n),
        );
        assert_eq!(sa.to_packed(), a);
        assert_eq!(sb.to_packed(), b);
        assert_eq!((sa.len(), sb.len()), (5, 4));
        assert_eq!(sa.common(&sb), 2);
        let empty = SpikeSet::from_packed(&[], c, n);
        assert!(empty.is_empty() && empty.to_packed().is_empty());
        assert_eq!(sa.common(&empty), 0);
        assert_eq!(empty, SpikeSet::from_sites(c, n, 0, []));
        assert_eq!(empty, SpikeSet::default());
        let by_sites =
            SpikeSet::from_sites(c, n, 5, [(0, &[0u32, 2][..]), (21, &[1, 2]), (49, &[2])]);
        assert_eq!(by_sites, sa);
        assert_ne!(sa, sb);
    }

    /// Built on threads, a set is the one-thread set, for lists above the
    /// threshold whose ranges of words split sites.
    #[test]
    fn a_set_built_on_threads_equals_the_one_built_on_one() {
        let (c, sites) = (7, 40_000);
        let list: Vec<u64> = (0..sites)
            .flat_map(|s| {
                (0..c)
                    .filter(move |ch| (s * 31 + ch * 7) % 3 != 0)
                    .map(move |ch| pack(s, ch))
            })
            .collect();
        assert!(list.len() > 1 << 16);
        let one = SpikeSet::from_packed(&list, c, sites * c);
        for threads in [2, 3, 8] {
            assert_eq!(SpikeSet::from_packed_on(&list, c, sites * c, threads), one);
        }
    }

    /// Lists in any order and with repeats give the set of their distinct
    /// spikes, each counted once: a bit set twice is one spike.
    #[test]
    fn repeats_and_any_order_count_each_spike_once() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        for (c, sites) in [(3usize, 50usize), (64, 9), (5, 300)] {
            let n = c * sites;
            for _ in 0..30 {
                let len = rng.gen_range(0..3 * n);
                let list: Vec<u64> = (0..len)
                    .map(|_| pack(rng.gen_range(0..sites), rng.gen_range(0..c)))
                    .collect();
                let mut want = list.clone();
                want.sort_unstable();
                want.dedup();
                let set = SpikeSet::from_packed(&list, c, n);
                assert_eq!(set.len(), want.len() as u64);
                assert_eq!(set.to_packed(), want);
                // The same spikes one site entry each, in the list's order.
                let one_each: Vec<(usize, [u32; 1])> = list
                    .iter()
                    .map(|&k| (unpack(k).0, [unpack(k).1 as u32]))
                    .collect();
                let entries = one_each.iter().map(|(s, ch)| (*s, &ch[..]));
                let by_sites = SpikeSet::from_sites(c, n, list.len(), entries);
                assert_eq!(by_sites.len(), want.len() as u64);
                assert_eq!(by_sites, set);
            }
        }
    }

    #[test]
    #[should_panic(expected = "outside the population")]
    fn a_spike_outside_the_population_is_refused() {
        SpikeSet::from_packed(&[pack(50, 0)], 3, 150);
    }
}
