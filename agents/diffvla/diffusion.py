"""DDIM for the truncated diffusion planner (after DiffusionDrive).

1000 training timesteps, scaled-linear betas, the network predicts the clean sample (x0). Training noises the
normalised anchors at t drawn in [0, truncation_train); inference noises them to t = truncation_infer and
denoises over `infer_timesteps` = (10, 0) as DiffusionDrive does: the step at 10 goes to 0, the step at 0 to the
clean sample (alpha_cumprod of the final step = 1, eta = 0).
"""

from __future__ import annotations

import torch


class DDIM:
    def __init__(self, train_timesteps: int = 1000, beta_start: float = 0.00085, beta_end: float = 0.012,
                 truncation_train: int = 50, truncation_infer: int = 8, infer_timesteps: tuple[int, ...] = (10, 0)):
        betas = torch.linspace(beta_start ** 0.5, beta_end ** 0.5, train_timesteps, dtype=torch.float64) ** 2
        self.train_timesteps = train_timesteps
        self.alphas_cumprod = torch.cumprod(1.0 - betas, dim=0).float()
        self.truncation_train = int(truncation_train)
        self.truncation_infer = int(truncation_infer)
        self.infer_timesteps = tuple(int(t) for t in infer_timesteps)
        if list(self.infer_timesteps) != sorted(self.infer_timesteps, reverse=True):
            raise ValueError(f"infer_timesteps must be decreasing, got {self.infer_timesteps}")

    @classmethod
    def from_config(cls, config) -> DDIM:
        return cls(train_timesteps=config.train_timesteps, truncation_train=config.truncation_train,
                   truncation_infer=config.truncation_infer, infer_timesteps=tuple(config.infer_timesteps))

    def alpha_bar(self, t: torch.Tensor | int, like: torch.Tensor) -> torch.Tensor:
        """alpha_cumprod at t (int or (B,) long), 1 where t < 0; shaped to broadcast against `like` (B, ...)."""
        t = torch.as_tensor(t, dtype=torch.long, device=like.device)
        table = self.alphas_cumprod.to(device=like.device, dtype=like.dtype)
        a = torch.where(t >= 0, table[t.clamp(min=0)], torch.ones((), dtype=like.dtype, device=like.device))
        if a.ndim == 0:
            return a
        return a.reshape(a.shape + (1,) * (like.ndim - a.ndim))

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, t: torch.Tensor | int) -> torch.Tensor:
        """q(x_t | x0) = sqrt(a_t) x0 + sqrt(1 - a_t) noise; t an int or (B,) per sample."""
        a = self.alpha_bar(t, x0)
        return a.sqrt() * x0 + (1.0 - a).sqrt() * noise

    def ddim_step(self, sample_t: torch.Tensor, predicted_x0: torch.Tensor, t: int, t_prev: int) -> torch.Tensor:
        """Deterministic DDIM (eta 0) from t to t_prev given the predicted clean sample; t_prev < 0 -> x0."""
        if t_prev < 0:
            return predicted_x0
        a_t = self.alpha_bar(int(t), sample_t)
        a_prev = self.alpha_bar(int(t_prev), sample_t)
        eps = (sample_t - a_t.sqrt() * predicted_x0) / (1.0 - a_t).sqrt().clamp(min=1e-8)
        return a_prev.sqrt() * predicted_x0 + (1.0 - a_prev).sqrt() * eps

    def sample_train_timesteps(self, batch: int, device=None, generator: torch.Generator | None = None):
        """(B,) long in [0, truncation_train)."""
        return torch.randint(0, self.truncation_train, (batch,), device=device, generator=generator)

    def noise_train(self, x0: torch.Tensor, generator: torch.Generator | None = None):
        """Training input: (noisy x_t clamped to [-1, 1], t (B,))."""
        t = self.sample_train_timesteps(x0.shape[0], x0.device, generator)
        noise = torch.randn(x0.shape, generator=generator, dtype=x0.dtype).to(x0.device)
        return self.add_noise(x0, noise, t).clamp(-1.0, 1.0), t

    def noise_infer(self, x0: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Inference start: the (normalised) anchors noised to t = truncation_infer, clamped to [-1, 1]."""
        noise = torch.randn(x0.shape, generator=generator, dtype=x0.dtype).to(x0.device)
        return self.add_noise(x0, noise, self.truncation_infer).clamp(-1.0, 1.0)

    def schedule(self) -> list[tuple[int, int]]:
        """Inference (t, t_prev) pairs: ((10, 0), (0, -1)) by default; -1 means the clean sample."""
        ts = list(self.infer_timesteps)
        return list(zip(ts, ts[1:] + [-1], strict=True))
