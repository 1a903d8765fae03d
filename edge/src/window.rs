//! The ring window the model reads: the last L samples of C channels, oldest first.

/// A fixed-size ring of the last `len` samples of `channels` values each. Pushing never
/// allocates; [`copy_channel_major`](Self::copy_channel_major) writes the model input
/// `[C, L]` (oldest sample first) into a caller-owned buffer.
///
/// Every window also carries a lineage for readers that follow it sample by sample (the
/// streaming embedding, [`crate::stream`]): [`seq`](Self::seq) counts the samples pushed, and
/// [`epoch`](Self::epoch) is unique to this window and changes on [`clear`](Self::clear) (a
/// clone gets its own), so that equal `(epoch, seq)` always means the same samples.
#[derive(Debug)]
pub struct RingWindow {
    channels: usize,
    len: usize,
    data: Vec<f32>,
    head: usize,
    filled: usize,
    seq: u64,
    epoch: u64,
}

static EPOCHS: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

fn new_epoch() -> u64 {
    EPOCHS.fetch_add(1, std::sync::atomic::Ordering::Relaxed)
}

impl Clone for RingWindow {
    fn clone(&self) -> Self {
        RingWindow {
            data: self.data.clone(),
            epoch: new_epoch(),
            ..*self
        }
    }
}

impl RingWindow {
    /// An empty window of `len` samples × `channels`.
    pub fn new(channels: usize, len: usize) -> Self {
        RingWindow {
            channels,
            len,
            data: vec![0.0; channels * len],
            head: 0,
            filled: 0,
            seq: 0,
            epoch: new_epoch(),
        }
    }

    /// Samples pushed since the window was made or last cleared.
    pub fn seq(&self) -> u64 {
        self.seq
    }

    /// This window's lineage: unique among windows, new after every [`clear`](Self::clear).
    pub fn epoch(&self) -> u64 {
        self.epoch
    }

    /// Samples held (up to [`len`](Self::len)).
    pub fn filled(&self) -> usize {
        self.filled
    }

    /// Channels per sample.
    pub fn channels(&self) -> usize {
        self.channels
    }

    /// Window length in samples.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether the window has no samples yet.
    pub fn is_empty(&self) -> bool {
        self.filled == 0
    }

    /// Whether `len` samples have been pushed.
    pub fn is_full(&self) -> bool {
        self.filled == self.len
    }

    /// Appends one sample (`channels` values), overwriting the oldest.
    pub fn push(&mut self, sample: &[f32]) {
        debug_assert_eq!(sample.len(), self.channels);
        let o = self.head * self.channels;
        self.data[o..o + self.channels].copy_from_slice(&sample[..self.channels]);
        self.head = (self.head + 1) % self.len;
        self.filled = (self.filled + 1).min(self.len);
        self.seq += 1;
    }

    /// Sample `i` counted from the oldest (0) to the newest (`len - 1`).
    pub fn sample(&self, i: usize) -> &[f32] {
        let start = if self.is_full() { self.head } else { 0 };
        let k = (start + i) % self.len;
        &self.data[k * self.channels..(k + 1) * self.channels]
    }

    /// Writes the window channel-major (`out[c * len + t]`, oldest first); `out` has
    /// `channels * len` values.
    pub fn copy_channel_major(&self, out: &mut [f32]) {
        let start = if self.is_full() { self.head } else { 0 };
        for t in 0..self.len {
            let k = (start + t) % self.len;
            let row = &self.data[k * self.channels..(k + 1) * self.channels];
            for (c, v) in row.iter().enumerate() {
                out[c * self.len + t] = *v;
            }
        }
    }

    /// Forgets every sample.
    pub fn clear(&mut self) {
        self.head = 0;
        self.filled = 0;
        self.seq = 0;
        self.epoch = new_epoch();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn channel_major_is_oldest_first_after_wrapping() {
        let mut w = RingWindow::new(2, 3);
        for i in 0..5 {
            w.push(&[i as f32, 10.0 + i as f32]);
        }
        let mut out = vec![0.0; 6];
        w.copy_channel_major(&mut out);
        assert_eq!(out, vec![2.0, 3.0, 4.0, 12.0, 13.0, 14.0]);
        assert_eq!(w.sample(0), &[2.0, 12.0]);
    }
}
