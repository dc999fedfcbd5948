"""DiffVLA's VLM guidance: the miniature VLM, its answer format and the adapter interface for a real VLM.

The answer is text such as 'DECELERATE, LEFT_CHANGE' (Senna's longitudinal and lateral decision words).
`MiniVLM` is a small multimodal transformer: the 64 x 64 palette "camera" becomes 64 patch tokens (8 x 8
pixels each, palette index -> learned colour embedding), the prompt's 12 token ids become text tokens; an
encoder mixes them and an answer decoder decodes the answer tokens autoregressively
(<bos> LONG , LAT <eos>), trained teacher-forced with cross-entropy.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Protocol

import numpy as np
import torch
import torch.nn.functional as F
from simdrive.agents.diffvla.config import CAMERA_PALETTE, CAMERA_SIZE, LATERAL, LONGITUDINAL, PROMPT_TOKENS
from torch import nn

# -- the answer vocabulary -------------------------------------------------------------------------
SPECIAL_TOKENS = ("<pad>", "<bos>", "<eos>")
ANSWER_VOCAB = SPECIAL_TOKENS + LONGITUDINAL + (",",) + LATERAL
PAD, BOS, EOS = 0, 1, 2
LONG_IDS = tuple(range(3, 3 + len(LONGITUDINAL)))
COMMA = 3 + len(LONGITUDINAL)
LAT_IDS = tuple(range(COMMA + 1, COMMA + 1 + len(LATERAL)))
ANSWER_LEN = 5  # <bos> LONG , LAT <eos>


def format_answer(long_idx: int, lat_idx: int) -> str:
    """(long_idx, lat_idx) -> 'DECELERATE, LEFT_CHANGE'."""
    return f"{LONGITUDINAL[int(long_idx)]}, {LATERAL[int(lat_idx)]}"


def parse_answer(text: str) -> tuple[int, int]:
    """'DECELERATE, LEFT_CHANGE' -> (index into LONGITUDINAL, index into LATERAL).

    Case and surrounding whitespace are ignored, a trailing period is allowed; anything else raises ValueError.
    """
    if not isinstance(text, str):
        raise ValueError(f"VLM answer must be text, got {type(text).__name__}")
    parts = [p.strip().upper() for p in text.strip().rstrip(".").split(",")]
    if len(parts) != 2:
        raise ValueError(f"unparseable VLM answer {text!r}: expected 'LONGITUDINAL, LATERAL', e.g. "
                         f"'KEEP, STRAIGHT'")
    long_word, lat_word = parts
    if long_word not in LONGITUDINAL:
        raise ValueError(f"unparseable VLM answer {text!r}: {long_word!r} is not one of {', '.join(LONGITUDINAL)}")
    if lat_word not in LATERAL:
        raise ValueError(f"unparseable VLM answer {text!r}: {lat_word!r} is not one of {', '.join(LATERAL)}")
    return LONGITUDINAL.index(long_word), LATERAL.index(lat_word)


def answer_tokens(long_idx: torch.Tensor, lat_idx: torch.Tensor) -> torch.Tensor:
    """(B,) decision indices -> (B, 5) answer token ids <bos> LONG , LAT <eos>."""
    b = long_idx.shape[0]
    out = torch.empty((b, ANSWER_LEN), dtype=torch.long, device=long_idx.device)
    out[:, 0] = BOS
    out[:, 1] = long_idx + LONG_IDS[0]
    out[:, 2] = COMMA
    out[:, 3] = lat_idx + LAT_IDS[0]
    out[:, 4] = EOS
    return out


def answer_class_weights(long_labels, lat_labels, power: float = 0.5, max_weight: float = 10.0) -> torch.Tensor:
    """Per answer-token CE weights (len(ANSWER_VOCAB),) from label frequencies: (count)^-power, normalised to a
    frequency-weighted mean of 1 within each decision group, capped at `max_weight`; classes never seen get the
    cap; structural tokens weigh 1."""
    weights = torch.ones(len(ANSWER_VOCAB))
    for labels, ids in ((long_labels, LONG_IDS), (lat_labels, LAT_IDS)):
        counts = torch.bincount(torch.as_tensor(np.asarray(labels), dtype=torch.long), minlength=len(ids)).double()
        w = torch.where(counts > 0, counts.clamp(min=1).pow(-power), torch.zeros_like(counts))
        mean = (w * counts).sum() / counts.sum().clamp(min=1)
        w = torch.where(counts > 0, w / mean.clamp(min=1e-12), torch.full_like(w, max_weight)).clamp(max=max_weight)
        weights[list(ids)] = w.float()
    return weights


class MiniVLM(nn.Module):
    """A miniature VLM: camera patches + prompt tokens -> encoder -> autoregressive answer decoder."""

    def __init__(self, prompt_vocab_size: int = 64, d_model: int = 96, layers: int = 3, heads: int = 4,
                 decoder_layers: int = 1, colour_dim: int = 8, patch: int = 8,
                 class_weights: torch.Tensor | None = None):
        super().__init__()
        if CAMERA_SIZE % patch:
            raise ValueError(f"patch {patch} must divide the camera size {CAMERA_SIZE}")
        self.patch = patch
        self.prompt_vocab_size = prompt_vocab_size
        grid = CAMERA_SIZE // patch
        self.colour = nn.Embedding(len(CAMERA_PALETTE), colour_dim)
        self.patch_proj = nn.Linear(colour_dim * patch * patch, d_model)
        self.patch_pos = nn.Parameter(torch.randn(grid * grid, d_model) * 0.02)
        self.text = nn.Embedding(prompt_vocab_size, d_model, padding_idx=0)
        self.text_pos = nn.Parameter(torch.randn(PROMPT_TOKENS, d_model) * 0.02)
        self.modality = nn.Parameter(torch.randn(2, d_model) * 0.02)
        enc = nn.TransformerEncoderLayer(d_model, heads, 2 * d_model, dropout=0.0, batch_first=True,
                                         norm_first=True)
        self.encoder = nn.TransformerEncoder(enc, layers, enable_nested_tensor=False)
        self.enc_norm = nn.LayerNorm(d_model)
        self.answer_embed = nn.Embedding(len(ANSWER_VOCAB), d_model)
        self.answer_pos = nn.Parameter(torch.randn(ANSWER_LEN, d_model) * 0.02)
        dec = nn.TransformerDecoderLayer(d_model, heads, 2 * d_model, dropout=0.0, batch_first=True,
                                         norm_first=True)
        self.decoder = nn.TransformerDecoder(dec, decoder_layers)
        self.dec_norm = nn.LayerNorm(d_model)
        self.head = nn.Linear(d_model, len(ANSWER_VOCAB))
        self.register_buffer("class_weights", torch.ones(len(ANSWER_VOCAB)) if class_weights is None
                             else torch.as_tensor(class_weights, dtype=torch.float32).clone())
        causal = torch.triu(torch.ones(ANSWER_LEN, ANSWER_LEN, dtype=torch.bool), diagonal=1)
        self.register_buffer("causal", causal, persistent=False)

    def image_tokens(self, camera: torch.Tensor) -> torch.Tensor:
        """camera (B, 64, 64) palette ids -> (B, 64, d) patch tokens."""
        b = camera.shape[0]
        p, g = self.patch, CAMERA_SIZE // self.patch
        x = self.colour(camera.long().clamp(0, len(CAMERA_PALETTE) - 1))  # (B, 64, 64, c)
        x = x.reshape(b, g, p, g, p, -1).permute(0, 1, 3, 2, 4, 5).reshape(b, g * g, -1)
        return self.patch_proj(x) + self.patch_pos + self.modality[0]

    def encode(self, camera: torch.Tensor, prompt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """camera (its `image_tokens`' input), prompt (B, 12) token ids -> (memory (B, images + 12, d), padding
        mask)."""
        img = self.image_tokens(camera)
        b = img.shape[0]
        prompt = prompt.long().clamp(0, self.prompt_vocab_size - 1)
        txt = self.text(prompt) + self.text_pos + self.modality[1]
        mask = torch.cat([torch.zeros(b, img.shape[1], dtype=torch.bool, device=img.device), prompt == 0], dim=1)
        memory = self.enc_norm(self.encoder(torch.cat([img, txt], dim=1), src_key_padding_mask=mask))
        return memory, mask

    def decode_logits(self, tokens: torch.Tensor, memory: torch.Tensor, memory_mask: torch.Tensor) -> torch.Tensor:
        """Answer prefix tokens (B, L) -> next-token logits (B, L, vocab)."""
        length = tokens.shape[1]
        x = self.answer_embed(tokens) + self.answer_pos[:length]
        x = self.decoder(x, memory, tgt_mask=self.causal[:length, :length], memory_key_padding_mask=memory_mask)
        return self.head(self.dec_norm(x))

    def loss(self, camera: torch.Tensor, prompt: torch.Tensor, long_idx: torch.Tensor,
             lat_idx: torch.Tensor) -> torch.Tensor:
        """Teacher-forced, class-weighted cross-entropy over the 4 answer tokens after <bos>."""
        memory, mask = self.encode(camera, prompt)
        tokens = answer_tokens(long_idx.long(), lat_idx.long())
        logits = self.decode_logits(tokens[:, :-1], memory, mask)
        return F.cross_entropy(logits.reshape(-1, logits.shape[-1]), tokens[:, 1:].reshape(-1),
                               weight=self.class_weights)

    @torch.no_grad()
    def decision_logits(self, camera: torch.Tensor, prompt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Greedy constrained decoding; returns the (B, 4) longitudinal and (B, 5) lateral logits at the two
        decision positions (the lateral ones conditioned on the chosen longitudinal word)."""
        memory, mask = self.encode(camera, prompt)
        b, words = camera.shape[0], len(LONG_IDS)
        # One decoder pass over the prefixes <bos> WORD , of every longitudinal word at once instead of two
        # passes: the causal mask makes position 0 the <bos> step, and position 2 of the chosen word's row the
        # second greedy step (same decisions; 1-4 % of a batch-1 plan saved, docs/benchmarks.md).
        word = torch.tensor(LONG_IDS, device=camera.device).repeat(b)
        prefixes = torch.stack([torch.full_like(word, BOS), word, torch.full_like(word, COMMA)], dim=1)
        logits = self.decode_logits(prefixes, memory.repeat_interleave(words, 0), mask.repeat_interleave(words, 0))
        logits = logits.reshape(b, words, 3, -1)
        long_logits = logits[:, 0, 0, list(LONG_IDS)]
        rows = torch.arange(b, device=camera.device)
        lat_logits = logits[rows, long_logits.argmax(-1), 2][:, list(LAT_IDS)]
        return long_logits, lat_logits

    @torch.no_grad()
    def decide(self, camera: torch.Tensor, prompt: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Batched greedy decoding constrained to valid words -> (long_idx (B,), lat_idx (B,)) int64."""
        long_logits, lat_logits = self.decision_logits(camera, prompt)
        return long_logits.argmax(-1), lat_logits.argmax(-1)


def camera_batch(images: torch.Tensor) -> torch.Tensor:
    """(B, cams, H, W, 3) uint8 -> (B * cams, 3, H, W) float in [0, 1]."""
    b, cams, h, w, _ = images.shape
    return images.permute(0, 1, 4, 2, 3).reshape(b * cams, 3, h, w).float() / 255.0


class CameraVLM(MiniVLM):
    """The sensor model's mini-VLM: the same encoder, answer decoder and loss, but its image tokens are patches of
    the front camera images (B, cams, H, W, 3) uint8 (`sensing.SENSOR_CAMERAS`, all prompted together as Senna
    prompts its multi-view images): a stride-4 and a stride-4 convolution give 16 x 16-pixel patches, each with a
    learned position per camera."""

    def __init__(self, prompt_vocab_size: int = 64, d_model: int = 96, layers: int = 3, heads: int = 4,
                 decoder_layers: int = 1, image_size: tuple[int, int, int] = (3, 90, 160),
                 class_weights: torch.Tensor | None = None):
        super().__init__(prompt_vocab_size, d_model, layers, heads, decoder_layers, class_weights=class_weights)
        del self.colour, self.patch_proj, self.patch_pos
        cams, height, width = image_size
        self.stem = nn.Sequential(nn.Conv2d(3, 24, 4, stride=4), nn.ReLU(), nn.Conv2d(24, d_model, 4, stride=4))
        self.grid = (height // 16, width // 16)
        self.patch_pos = nn.Parameter(torch.randn(cams * self.grid[0] * self.grid[1], d_model) * 0.02)

    def image_tokens(self, images: torch.Tensor) -> torch.Tensor:
        """images (B, cams, H, W, 3) uint8 -> (B, cams * patches, d) patch tokens."""
        patches = self.stem(camera_batch(images) - 0.5)[..., : self.grid[0], : self.grid[1]]  # (B * cams, d, gh, gw)
        b = images.shape[0]
        return patches.flatten(2).transpose(1, 2).reshape(b, -1, patches.shape[1]) + self.patch_pos + self.modality[0]


# -- the adapter interface ---------------------------------------------------------------------------
class VLMAdapter(Protocol):
    """What DiffVLA needs of a VLM: front-view images (H x W x 3 uint8, oldest first) and a prompt -> answer text
    such as 'DECELERATE, LEFT_CHANGE' (parsed by `parse_answer`)."""

    def answer(self, images: list[np.ndarray], prompt: str) -> str: ...


_PALETTE = np.asarray(CAMERA_PALETTE, dtype=np.int32)


def rgb_to_palette(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB -> (64, 64) int64 palette indices (nearest palette colour; nearest-pixel resampling
    if the image is not 64 x 64)."""
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] < 3:
        raise ValueError(f"expected an H x W x 3 image, got shape {image.shape}")
    h, w = image.shape[:2]
    if (h, w) != (CAMERA_SIZE, CAMERA_SIZE):
        rows = ((np.arange(CAMERA_SIZE) + 0.5) * h / CAMERA_SIZE).astype(int)
        cols = ((np.arange(CAMERA_SIZE) + 0.5) * w / CAMERA_SIZE).astype(int)
        image = image[rows][:, cols]
    rgb = image[..., :3].astype(np.int32)
    dist = ((rgb[:, :, None, :] - _PALETTE[None, None]) ** 2).sum(-1)
    return dist.argmin(-1).astype(np.int64)


class MiniVLMAdapter:
    """`VLMAdapter` over a `MiniVLM`: uses the last (current) image; `tokenize(text) -> (12,) int ids`."""

    def __init__(self, model: MiniVLM, tokenize: Callable[[str], Sequence[int] | np.ndarray]):
        self.model = model
        self.tokenize = tokenize

    def answer(self, images: list[np.ndarray], prompt: str) -> str:
        if not images:
            raise ValueError("MiniVLMAdapter.answer needs at least one image")
        device = next(self.model.parameters()).device
        camera = torch.as_tensor(rgb_to_palette(images[-1]), device=device)[None]
        ids = torch.as_tensor(np.asarray(self.tokenize(prompt), dtype=np.int64), device=device)
        if ids.shape != (PROMPT_TOKENS,):
            raise ValueError(f"tokenize must return ({PROMPT_TOKENS},) ids, got shape {tuple(ids.shape)}")
        was_training = self.model.training
        self.model.eval()
        try:
            long_idx, lat_idx = self.model.decide(camera, ids[None])
        finally:
            self.model.train(was_training)
        return format_answer(int(long_idx[0]), int(lat_idx[0]))
