"""The paper's models in one file: TCTST (channel-wise embedding + Transformer over channel
tokens), its pre-training network, and the learned baselines (biLSTM, TCN, PatchTST).

Shapes: B batch, C sensor channels, G = 3 phase-state channels, C' = C + G tokens,
L look-back window, E embedding dimension.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch
from torch import nn
import torch.nn.functional as F

TERRAINS = ["LW", "SA", "SD", "SLA", "SLD", "ST"]
"""Terrain class order of the terrain head (the schemas' `Terrain::ALL` order)."""

N_PHASE_STATE = 3  # G = [cos 2πφ, sin 2πφ, φ']


@dataclass
class ModelConfig:
    arch: str = "tctst"  # tctst | bilstm | tcn | patchtst
    embedding: str = "tcn"  # TCTST embedding (Table I): tcn | rnn | mlp | patch
    n_channels: int = 21  # C: sensor channels of the layout
    window: int = 100  # L_B, samples
    phase_channels: bool = True  # append the 3 G channels (zeros outside pre-training)
    emb_dim: int = 96  # E
    # TCTST's channel positional encoding: "scalar" is the paper's (Section II-B: one learnable
    # value per token, broadcast over the E features); "vector" learns an E-vector per token.
    channel_pos: str = "scalar"
    n_heads: int = 4
    n_layers: int = 4  # N encoder layers (and N decoder layers when pre-training)
    mlp_ratio: float = 4.0
    latent_dim: int = 128  # hidden width of the output FFN
    dropout: float = 0.1
    terrain_head: bool = False  # second output: terrain logits over TERRAINS
    # The terrain head reads the pooled features without back-propagating into them (and
    # without touching the global RNG): the phase output is exactly that of the model
    # without the head trained with the same seed.
    terrain_detach: bool = False
    # Baselines (the paper's Section III-E sizes).
    lstm_hidden: int = 192
    lstm_layers: int = 4
    baseline_dim: int = 384
    patch_len: int = 10
    # Peak channels (`PeakFeatures`): for each of these sensor channels (indices into the
    # layout), two derived channels computed inside the model from the window itself: how far
    # the channel is below its maximum over the last `peak_window` samples, and how many
    # samples ago that maximum was. Empty: none (the paper's models).
    peak_channels: list[int] = field(default_factory=list)
    peak_window: int = 100

    @property
    def n_inputs(self) -> int:
        """Channels the network reads: the sensors and the derived peak channels."""
        return self.n_channels + 2 * len(self.peak_channels)

    @property
    def tokens(self) -> int:
        return self.n_inputs + (N_PHASE_STATE if self.phase_channels else 0)

    def to_dict(self) -> dict:
        return asdict(self)


PRESETS = {
    # The paper's best model size (Section III-C).
    "paper": dict(emb_dim=384, n_heads=8, n_layers=8),
    # The paper's Table II first row: 0.04 % RMSE from the best at a fraction of the cost.
    "edge": dict(emb_dim=96, n_heads=4, n_layers=4),
    # Table II's second row (E 192, 6 heads, 6 layers): between the two in size and cost.
    "mid": dict(emb_dim=192, n_heads=6, n_layers=6),
    # For tests and the `ci` budget.
    "tiny": dict(emb_dim=32, n_heads=2, n_layers=1, latent_dim=32, lstm_hidden=32,
                 lstm_layers=1, baseline_dim=64),
}


def preset(name: str, **over) -> ModelConfig:
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; choose one of {sorted(PRESETS)}")
    return ModelConfig(**{**PRESETS[name], **over})


class Normalise(nn.Module):
    """Per-channel (x - mean) / std with statistics stored as buffers, so that the exported
    graph takes raw SI samples."""

    def __init__(self, n_channels: int):
        super().__init__()
        self.register_buffer("mean", torch.zeros(n_channels))
        self.register_buffer("std", torch.ones(n_channels))

    def set(self, mean, std):
        self.mean.copy_(torch.as_tensor(mean, dtype=torch.float32))
        self.std.copy_(torch.as_tensor(std, dtype=torch.float32).clamp_min(1e-6))

    def forward(self, x):  # [B, C, L]
        if hasattr(self, "cal_off"):  # a per-wearer input calibration being fitted (`api.calibrate_inputs`)
            mean = self.mean + self.cal_off * self.std
            std = self.std * torch.exp(self.cal_lg)
            return (x - mean[None, :, None]) / std[None, :, None]
        return (x - self.mean[None, :, None]) / self.std[None, :, None]


class PeakFeatures(nn.Module):
    """Derived channels of a few sensor channels, computed from the window in the graph: for
    channel c at each sample t of the window, `drop` = max(z_c[t−W+1..t]) − z_c[t] and `age` =
    (t − the latest sample where that maximum is reached) / W, W = `peak_window`, the maximum
    taken over what the window holds (its first W − 1 samples see a shorter past).

    The gait-phase labels of hip-exoskeleton recordings are often tied to an extreme of the hip
    angle (in `hipexo10` every labelled heel strike is a local maximum of the left hip angle,
    `docs/benchmark-hipexo10`): the two channels give the network the time since the last
    extreme at sample resolution, which a convolution and max-pool stack reads only coarsely.
    Causal (each value uses the past only), a function of the window (so training augmentations
    that change the window, such as the time warp, change them consistently), and exported with
    the model: the device's input contract stays the layout's sensor channels. Without channels
    the module is the identity."""

    BIG = 1.0e4

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.channels = [int(c) for c in cfg.peak_channels]
        bad = [c for c in self.channels if not 0 <= c < cfg.n_channels]
        if bad:
            raise ValueError(f"peak channels {bad} outside the {cfg.n_channels} sensor channels")
        w, L = int(cfg.peak_window), int(cfg.window)
        if self.channels and not 2 <= w <= 4 * L:
            raise ValueError(f"peak_window {w} must be between 2 and 4× the window ({L})")
        self.w = w
        if self.channels:
            # idx[t, k]: sample t − k of the window in the series padded with W − 1 samples in front.
            t = torch.arange(L)[:, None]
            k = torch.arange(w)[None, :]
            self.register_buffer("idx", (t + (w - 1) - k).reshape(-1), persistent=False)

    def forward(self, z):  # [B, C, L] -> [B, C + 2·len(channels), L]
        if not self.channels:
            return z
        b, _, L = z.shape
        out = [z]
        pad = torch.full((b, self.w - 1), -self.BIG, dtype=z.dtype, device=z.device)
        for c in self.channels:
            s = z[:, c, :]
            # [B, L, W], k = 0 the newest; a Gather along one axis (tract runs it as a copy)
            win = torch.index_select(torch.cat([pad, s], dim=1), 1, self.idx).reshape(b, L, self.w)
            m = win.amax(dim=2)
            age = win.argmax(dim=2).to(z.dtype)  # the first maximum: the newest sample reaching it
            out += [(m - s)[:, None, :], (age / self.w)[:, None, :]]
        return torch.cat(out, dim=1)


class ChannelTCN(nn.Module):
    """The paper's Fig. 2: each channel alone through Conv1d 1→32 k3 (same), ReLU, max-pool 2,
    Conv1d 32→64 k3, ReLU, max-pool 2, flatten, linear to E."""

    def __init__(self, window: int, emb: int):
        super().__init__()
        self.net = nn.Sequential(
            nn.Conv1d(1, 32, 3, padding=1), nn.ReLU(), nn.MaxPool1d(2),
            nn.Conv1d(32, 64, 3, padding=1), nn.ReLU(), nn.MaxPool1d(2),
            nn.Flatten(), nn.Linear(64 * (window // 4), emb),
        )

    def forward(self, x):  # [B*C', L] -> [B*C', E]
        if not self.training:
            return self.net(x[:, None, :])  # the graph the export traces and rewrites
        # Training: the same values in fewer passes over the large activations — each pool as a
        # maximum over sample pairs (the first on ties, as MaxPool1d), the ReLU after it
        # (relu(max(a, b)) = max(relu(a), relu(b))): the embedding's forward and backward take
        # about 0.7× the time of the sequential form on one CPU thread.
        n = self.net
        h = x[:, None, :]
        for conv in (n[0], n[3]):
            h = conv(h)
            h = F.relu(h[..., : h.shape[-1] // 2 * 2].unflatten(-1, (h.shape[-1] // 2, 2)).max(dim=-1).values)
        return n[7](h.flatten(1))


class ChannelRNN(nn.Module):
    """Table I `RNN` embedding: a GRU over time per channel, last hidden state as the token.

    Smaller than the paper's (two recurrent layers of 192 and a linear map to E = 384): one
    layer of E units, which at the `edge` preset's E = 96 costs about a sixteenth of the
    paper's form per step; over 24 channel sequences per window the recurrent embedding is
    already the slowest of the four on a CPU."""

    def __init__(self, window: int, emb: int):
        super().__init__()
        self.rnn = nn.GRU(1, emb, batch_first=True)

    def forward(self, x):
        out, _ = self.rnn(x[:, :, None])
        return out[:, -1]


class ChannelMLP(nn.Module):
    """Table I `MLP` embedding: two linear maps with a ReLU, L → E → E (the paper's, at
    E = 384: 100 → 192 → 384)."""

    def __init__(self, window: int, emb: int):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(window, emb), nn.ReLU(), nn.Linear(emb, emb))

    def forward(self, x):
        return self.net(x)


class ChannelPatch(nn.Module):
    """Table I `Patch` embedding: non-overlapping patches of 10 samples, linear, ReLU, linear."""

    def __init__(self, window: int, emb: int, patch: int = 10):
        super().__init__()
        self.patch = patch
        self.n = window // patch
        self.proj = nn.Linear(patch, 32)
        self.out = nn.Linear(32 * self.n, emb)

    def forward(self, x):
        p = x[:, : self.n * self.patch].reshape(x.shape[0], self.n, self.patch)
        return self.out(torch.relu(self.proj(p)).flatten(1))


CHANNEL_POS = ["scalar", "vector"]
EMBEDDINGS = {"tcn": ChannelTCN, "rnn": ChannelRNN, "mlp": ChannelMLP, "patch": ChannelPatch}


def encoder_layers(cfg: ModelConfig, n: int) -> nn.TransformerEncoder:
    layer = nn.TransformerEncoderLayer(
        d_model=cfg.emb_dim, nhead=cfg.n_heads, dim_feedforward=int(cfg.mlp_ratio * cfg.emb_dim),
        dropout=cfg.dropout, activation="relu", batch_first=True, bias=True,
    )
    return nn.TransformerEncoder(layer, n, enable_nested_tensor=False)


def head(d_in: int, latent: int, dropout: float, out: int) -> nn.Sequential:
    return nn.Sequential(nn.Linear(d_in, latent), nn.ReLU(), nn.Dropout(dropout), nn.Linear(latent, out))


class TCTSTBackbone(nn.Module):
    """Normalisation, phase-state channels, channel-wise embedding, positional encoding and
    the Transformer encoder: shared by TCTST and its pre-training network."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        if cfg.embedding not in EMBEDDINGS:
            raise ValueError(f"unknown embedding {cfg.embedding!r}; choose one of {sorted(EMBEDDINGS)}")
        self.cfg = cfg
        self.norm = Normalise(cfg.n_channels)
        self.peaks = PeakFeatures(cfg)
        self.embed = EMBEDDINGS[cfg.embedding](cfg.window, cfg.emb_dim)
        # The paper: a 1-D learnable parameter of size C', broadcast to [C', E] ("scalar"); or
        # one learnable E-vector per token ("vector").
        if cfg.channel_pos not in CHANNEL_POS:
            raise ValueError(f"unknown channel_pos {cfg.channel_pos!r}; choose one of {CHANNEL_POS}")
        self.pos = nn.Parameter(torch.zeros(cfg.tokens, 1 if cfg.channel_pos == "scalar" else cfg.emb_dim))
        self.encoder = encoder_layers(cfg, cfg.n_layers)
        if cfg.phase_channels:
            self.register_buffer("g_zeros", torch.zeros(1, N_PHASE_STATE, cfg.window), persistent=False)

    def tokens_input(self, x, g=None):
        """[B, C, L] raw → [B, C', L] normalised, with the peak and G channels (G zeros when `g`
        is None)."""
        x = self.peaks(self.norm(x))
        if self.cfg.phase_channels:
            if g is None:
                g = self.g_zeros.expand(x.shape[0], -1, -1)
            x = torch.cat([x, g], dim=1)
        return x

    def embed_tokens(self, z):  # [B, C', L] -> [B, C', E]
        b, c, l = z.shape
        return self.embed(z.reshape(b * c, l)).reshape(b, c, -1) + self.pos

    def sensor_tokens(self, x):  # [B, C, L] raw -> [B, C + peak channels, E]: the sensor channels embedded
        z = self.peaks(self.norm(x))
        b, c, length = z.shape
        return self.embed(z.reshape(b * c, length)).reshape(b, c, -1)

    def zero_g_tokens(self):  # -> [1, 3, E]: the embedding of the G channels when they are zeros
        return self.embed(self.g_zeros[0]).reshape(1, N_PHASE_STATE, -1)

    def forward(self, x, g=None):  # -> [B, C', E]
        if g is None and self.cfg.phase_channels:
            # Outside pre-training the G tokens are zeros: their embedding is the same for
            # every window, so it is computed once per batch, not once per window (the same
            # values and gradients; with the TCN embedding's training form, a training step of
            # the `edge` preset takes 0.58x the time it did).
            e = self.sensor_tokens(x)
            e0 = self.zero_g_tokens().expand(e.shape[0], -1, -1)
            return self.encoder(torch.cat([e, e0], dim=1) + self.pos)
        return self.encoder(self.embed_tokens(self.tokens_input(x, g)))


class TCTST(nn.Module):
    """TCTST: backbone, mean over channel tokens, FFN E→128→ReLU→dropout→3; optionally a
    terrain head on the same pooled features."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.backbone = TCTSTBackbone(cfg)
        self.head = head(cfg.emb_dim, cfg.latent_dim, cfg.dropout, 3)
        self.terrain = None
        if cfg.terrain_head:
            if cfg.terrain_detach:
                with torch.random.fork_rng(devices=[]):
                    torch.manual_seed(torch.initial_seed() + 7919)
                    self.terrain = head(cfg.emb_dim, cfg.latent_dim, cfg.dropout, len(TERRAINS))
            else:
                self.terrain = head(cfg.emb_dim, cfg.latent_dim, cfg.dropout, len(TERRAINS))

    @property
    def norm(self) -> Normalise:
        return self.backbone.norm

    def forward(self, x):  # [B, C, L] -> G [B, 3] (, terrain logits [B, 6])
        h = self.backbone(x).mean(dim=1)
        g = self.head(h)
        if self.terrain is None:
            return g
        if self.cfg.terrain_detach:
            if self.training:
                with torch.random.fork_rng(devices=[]):
                    return g, self.terrain(h.detach())
            return g, self.terrain(h.detach())
        return g, self.terrain(h)


class Pretrainer(nn.Module):
    """Channel-wise masked reconstruction (the paper's Fig. 3): the TCTST backbone, an N-layer
    Transformer decoder and a linear map from C'×E to C'×L.

    Ablations (Table III): `decoder=False` (no decoder layers), `target="feature"` (reconstruct
    the embedding of the masked tokens instead of the series), `masking="2d"` (mask random
    (channel, time) elements instead of whole channels); `cfg.phase_channels=False` drops G.
    """

    def __init__(self, cfg: ModelConfig, decoder: bool = True, target: str = "series",
                 masking: str = "channel", mask_ratio: float = 0.3):
        super().__init__()
        if target not in ("series", "feature") or masking not in ("channel", "2d"):
            raise ValueError("target must be series|feature and masking channel|2d")
        self.cfg, self.target, self.masking, self.mask_ratio = cfg, target, masking, mask_ratio
        self.backbone = TCTSTBackbone(cfg)
        self.decoder = encoder_layers(cfg, cfg.n_layers) if decoder else nn.Identity()
        c = cfg.tokens
        out = c * cfg.window if target == "series" else c * cfg.emb_dim
        self.proj = nn.Linear(c * cfg.emb_dim, out)

    def n_masked(self) -> int:
        return int(round(self.cfg.tokens * self.mask_ratio))

    def make_mask(self, b: int, device=None, generator=None):
        """Boolean mask [B, C', L]: exactly round(C'·M_R) whole channels per sample (channel
        masking), or a fraction M_R of the elements (2-D masking)."""
        c, l = self.cfg.tokens, self.cfg.window
        if self.masking == "channel":
            scores = torch.rand(b, c, device=device, generator=generator)
            idx = scores.argsort(dim=1)[:, : self.n_masked()]
            m = torch.zeros(b, c, dtype=torch.bool, device=device)
            m.scatter_(1, idx, True)
            return m[:, :, None].expand(b, c, l)
        return torch.rand(b, c, l, device=device, generator=generator) < self.mask_ratio

    def forward(self, x, g, mask=None):
        """x raw [B, C, L], g [B, 3, L] → (loss, reconstruction)."""
        bb = self.backbone
        z = bb.tokens_input(x, g if self.cfg.phase_channels else None)  # [B, C', L]
        if mask is None:
            mask = self.make_mask(z.shape[0], z.device)
        zin = z.masked_fill(mask, 0.0)
        h = bb.encoder(bb.embed_tokens(zin))
        h = self.decoder(h)
        b, c, l = z.shape
        rec = self.proj(h.flatten(1))
        if self.target == "series":
            rec = rec.reshape(b, c, l)
            err = (rec - z) ** 2
            loss = (err * mask).sum() / mask.sum().clamp_min(1)
        else:
            with torch.no_grad():
                tgt = bb.embed_tokens(z)
            rec = rec.reshape(b, c, -1)
            tok = mask.any(dim=2)  # [B, C']
            err = ((rec - tgt) ** 2).mean(dim=2)
            loss = (err * tok).sum() / tok.sum().clamp_min(1)
        return loss, rec


class BiLSTM(nn.Module):
    """Baseline: 4-layer bidirectional LSTM (192 per direction), last time step, shared FFN."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.norm = Normalise(cfg.n_channels)
        self.peaks = PeakFeatures(cfg)
        self.lstm = nn.LSTM(cfg.n_inputs, cfg.lstm_hidden, cfg.lstm_layers, batch_first=True,
                            bidirectional=True)
        self.head = head(2 * cfg.lstm_hidden, cfg.latent_dim, cfg.dropout, 3)

    def forward(self, x):
        out, _ = self.lstm(self.peaks(self.norm(x)).transpose(1, 2))  # [B, L, 2H]
        return self.head(out[:, -1])


class TCNBaseline(nn.Module):
    """Baseline: conv 32 then 64 over all channels, k3 same padding, ReLU and max-pool 2 after
    each, flatten, linear to 384, shared FFN."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.norm = Normalise(cfg.n_channels)
        self.peaks = PeakFeatures(cfg)
        d = cfg.baseline_dim
        self.net = nn.Sequential(
            nn.Conv1d(cfg.n_inputs, 32, 3, padding=1), nn.ReLU(), nn.MaxPool1d(2),
            nn.Conv1d(32, 64, 3, padding=1), nn.ReLU(), nn.MaxPool1d(2),
            nn.Flatten(), nn.Linear(64 * (cfg.window // 4), d),
        )
        self.head = head(d, cfg.latent_dim, cfg.dropout, 3)

    def forward(self, x):
        return self.head(self.net(self.peaks(self.norm(x))))


class PatchTST(nn.Module):
    """Baseline: patches of 10 samples with stride 10 over all channels, linear to 384,
    learnable positional embedding, Transformer (8 layers × 8 heads at paper size, MLP ratio
    4), mean over patches, shared FFN."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        self.norm = Normalise(cfg.n_channels)
        self.peaks = PeakFeatures(cfg)
        self.p = cfg.patch_len
        self.n = cfg.window // self.p
        d = cfg.baseline_dim
        self.proj = nn.Linear(cfg.n_inputs * self.p, d)
        self.pos = nn.Parameter(torch.zeros(1, self.n, d))
        sub = ModelConfig(**{**cfg.to_dict(), "emb_dim": d})
        self.encoder = encoder_layers(sub, cfg.n_layers)
        self.head = head(d, cfg.latent_dim, cfg.dropout, 3)

    def forward(self, x):
        x = self.peaks(self.norm(x))[:, :, : self.n * self.p]  # [B, C + peak channels, n·p]
        b, c, _ = x.shape
        patches = x.reshape(b, c, self.n, self.p).permute(0, 2, 1, 3).reshape(b, self.n, c * self.p)
        h = self.encoder(self.proj(patches) + self.pos)
        return self.head(h.mean(dim=1))


ARCHS = {"tctst": TCTST, "bilstm": BiLSTM, "tcn": TCNBaseline, "patchtst": PatchTST}


class Ensemble(nn.Module):
    """Several fitted phase models as one: G = the mean of the members' G. Each member reads the
    last `windows[i]` samples of the window (the ensemble's window is the longest), so members
    of different look-backs and architectures combine; each keeps its own normalisation. The
    mean of the (cos, sin) pairs is not renormalised: its norm falls below 1 where the members
    disagree, which the edge's output check sees. Members with a terrain head are refused (their
    terrain outputs would need a rule of their own)."""

    def __init__(self, members: list[nn.Module], windows: list[int]):
        super().__init__()
        if len(members) < 2:
            raise ValueError(f"an ensemble needs at least 2 members, got {len(members)}")
        if len(windows) != len(members):
            raise ValueError(f"{len(members)} members but {len(windows)} windows")
        if any(getattr(m, "terrain", None) is not None for m in members):
            raise ValueError("ensemble members must not have a terrain head")
        self.members = nn.ModuleList(members)
        self.windows = [int(w) for w in windows]
        self.window = max(self.windows)

    def forward(self, x):  # [B, C, L] -> [B, 3]
        L = x.shape[2]
        outs = [m(x if w == L else x[:, :, L - w:]) for m, w in zip(self.members, self.windows)]
        return torch.stack(outs, dim=0).mean(dim=0)


def build_ensemble(member_configs: list[dict]) -> Ensemble:
    """An untrained ensemble of the given member model configurations."""
    return Ensemble([build(ModelConfig(**mc)) for mc in member_configs], [mc["window"] for mc in member_configs])


def build(cfg: ModelConfig) -> nn.Module:
    if cfg.arch not in ARCHS:
        raise ValueError(f"unknown architecture {cfg.arch!r}; choose one of {sorted(ARCHS)}")
    if cfg.window < 8:
        raise ValueError(f"window {cfg.window} too short (≥ 8 samples)")
    return ARCHS[cfg.arch](cfg)


def n_params(m: nn.Module) -> int:
    return sum(p.numel() for p in m.parameters())
