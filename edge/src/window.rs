//! The ring window the model reads: the last L samples of C channels, oldest first.

/// A fixed-size ring of the last `capacity` samples of `channels` values each, read as a
/// window of the last `len` samples (`len` ≤ `capacity`). Pushing never allocates;
/// [`copy_channel_major`](Self::copy_channel_major) writes the model input `[C, L]` (oldest
/// sample first) into a caller-owned buffer. [`set_len`](Self::set_len) changes the window
/// length within the capacity without allocating or forgetting samples, so that a model of
/// another look-back can replace the running one between two ticks and read its full window
/// at once.
///
/// Every window also carries a lineage for readers that follow it sample by sample (the
/// streaming embedding, [`crate::engine::stream`]): [`seq`](Self::seq) counts the samples pushed, and
/// [`epoch`](Self::epoch) is unique to this window and changes on [`clear`](Self::clear) (a
/// clone gets its own), so that equal `(epoch, seq)` always means the same samples (the last
/// `len` of them for a reader of window length `len`).
#[derive(Debug)]
pub struct RingWindow {
    channels: usize,
    len: usize,
    cap: usize,
    data: Vec<f32>,
    head: usize,
    count: usize,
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
    /// An empty window of `len` samples × `channels` (capacity `len`).
    pub fn new(channels: usize, len: usize) -> Self {
        Self::with_capacity(channels, len, len)
    }

    /// An empty window of `len` samples × `channels` that keeps the last `capacity` samples
    /// (at least `len`), so that [`set_len`](Self::set_len) can lengthen it up to `capacity`.
    pub fn with_capacity(channels: usize, len: usize, capacity: usize) -> Self {
        let len = len.max(1);
        let cap = capacity.max(len);
        RingWindow {
            channels,
            len,
            cap,
            data: vec![0.0; channels * cap],
            head: 0,
            count: 0,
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

    /// Samples held in the window (up to [`len`](Self::len)).
    pub fn filled(&self) -> usize {
        self.count.min(self.len)
    }

    /// Channels per sample.
    pub fn channels(&self) -> usize {
        self.channels
    }

    /// Window length in samples.
    pub fn len(&self) -> usize {
        self.len
    }

    /// The longest window [`set_len`](Self::set_len) accepts: the samples kept.
    pub fn capacity(&self) -> usize {
        self.cap
    }

    /// Sets the window length to `len` (1 ..= [`capacity`](Self::capacity)); the samples
    /// kept stay, so a longer window is full at once when enough samples were pushed. Returns
    /// false, changing nothing, for a length out of range. Never allocates.
    pub fn set_len(&mut self, len: usize) -> bool {
        if len == 0 || len > self.cap {
            return false;
        }
        self.len = len;
        true
    }

    /// Whether the window has no samples yet.
    pub fn is_empty(&self) -> bool {
        self.count == 0
    }

    /// Whether `len` samples have been pushed.
    pub fn is_full(&self) -> bool {
        self.count >= self.len
    }

    /// Appends one sample (`channels` values), overwriting the oldest kept.
    pub fn push(&mut self, sample: &[f32]) {
        debug_assert_eq!(sample.len(), self.channels);
        let o = self.head * self.channels;
        self.data[o..o + self.channels].copy_from_slice(&sample[..self.channels]);
        self.head = (self.head + 1) % self.cap;
        self.count = (self.count + 1).min(self.cap);
        self.seq += 1;
    }

    /// Ring index of the window's oldest slot. Before the window is full no slot has wrapped
    /// since the last clear, so the oldest sample is slot 0.
    fn start(&self) -> usize {
        if self.is_full() {
            (self.head + self.cap - self.len) % self.cap
        } else {
            0
        }
    }

    /// Sample `i` counted from the oldest (0) to the newest (`len - 1`).
    pub fn sample(&self, i: usize) -> &[f32] {
        let k = (self.start() + i) % self.cap;
        &self.data[k * self.channels..(k + 1) * self.channels]
    }

    /// Writes the window channel-major (`out[c * len + t]`, oldest first); `out` has
    /// `channels * len` values.
    pub fn copy_channel_major(&self, out: &mut [f32]) {
        let start = self.start();
        for t in 0..self.len {
            let k = (start + t) % self.cap;
            let row = &self.data[k * self.channels..(k + 1) * self.channels];
            for (c, v) in row.iter().enumerate() {
                out[c * self.len + t] = *v;
            }
        }
    }

    /// Forgets every sample.
    pub fn clear(&mut self) {
        self.head = 0;
        self.count = 0;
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

    #[test]
    fn a_longer_window_within_the_capacity_reads_the_samples_kept() {
        let mut w = RingWindow::with_capacity(2, 3, 5);
        assert_eq!((w.len(), w.capacity()), (3, 5));
        for i in 0..7 {
            w.push(&[i as f32, 10.0 + i as f32]);
        }
        let mut out = vec![0.0; 6];
        w.copy_channel_major(&mut out);
        assert_eq!(out, vec![4.0, 5.0, 6.0, 14.0, 15.0, 16.0]);
        let before = w.epoch();
        assert!(w.set_len(5));
        assert!(w.is_full() && w.filled() == 5 && w.epoch() == before);
        let mut out = vec![0.0; 10];
        w.copy_channel_major(&mut out);
        assert_eq!(
            out,
            vec![2.0, 3.0, 4.0, 5.0, 6.0, 12.0, 13.0, 14.0, 15.0, 16.0]
        );
        assert_eq!(w.sample(0), &[2.0, 12.0]);
        assert_eq!(w.sample(4), &[6.0, 16.0]);
        assert!(!w.set_len(6) && !w.set_len(0) && w.len() == 5);
        assert!(w.set_len(2));
        assert_eq!(w.sample(0), &[5.0, 15.0]);
    }

    #[test]
    fn a_window_lengthened_before_enough_samples_waits_for_them() {
        let mut w = RingWindow::with_capacity(1, 2, 4);
        for i in 0..3 {
            w.push(&[i as f32]);
        }
        assert!(w.is_full());
        assert!(w.set_len(4));
        assert!(!w.is_full() && w.filled() == 3);
        assert_eq!(w.sample(0), &[0.0]);
        w.push(&[3.0]);
        assert!(w.is_full());
        let mut out = vec![0.0; 4];
        w.copy_channel_major(&mut out);
        assert_eq!(out, vec![0.0, 1.0, 2.0, 3.0]);
    }
}
