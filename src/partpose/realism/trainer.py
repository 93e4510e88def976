"""Time-budgeted, resumable CycleGAN training: synthetic renders (domain X) <-> real camera images (domain Y).

Objective (Zhu et al. 2017, "Unpaired Image-to-Image Translation using Cycle-Consistent Adversarial Networks",
eq. 3, LSGAN form): ``L_GAN(G, D_Y) + L_GAN(F, D_X) + lambda_cyc (|F(G(x)) - x| + |G(F(y)) - y|)``
[+ ``lambda_id (|G(y) - y| + |F(x) - x|)``]; seed 000 eq. (2) adds its gradient loss ``alpha |Grad(x) - Grad(G(x))|``
(and the same for F). Presets pick the generator (hybrid attention or not) and the gradient term.
"""

from __future__ import annotations

import dataclasses
import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from partpose.data.io import write_image_atomic, write_json_atomic
from partpose.errors import InputError

#: preset -> (gradient loss, hybrid attention)
PRESETS = {
    "cyclegan": (False, False),
    "cyclegan+grad": (True, False),
    "cyclegan+attn": (False, True),
    "seed000": (True, True),
}


@dataclass(frozen=True)
class TrainSettings:
    preset: str = "seed000"
    minutes: float = 5.0  # total wall-clock budget of the run, resumed runs included
    patch_px: int = 64
    batch: int = 4
    ngf: int = 16
    blocks: int = 3
    ndf: int = 32
    lr: float = 2e-4
    lambda_cyc: float = 10.0
    lambda_id: float = 0.0
    alpha_grad: float = 5.0
    max_synthetic: int = 200  # images held in memory (a reproducible random subset)
    seed: int = 0
    checkpoint_s: float = 60.0
    sample_s: float = 60.0
    threads: int = 1

    def __post_init__(self):
        if self.preset not in PRESETS:
            raise InputError(f"unknown preset {self.preset!r}; choose from {', '.join(PRESETS)}")
        if self.patch_px % 4 or self.patch_px < 32:
            raise InputError(f"--patch-px must be a multiple of 4 and >= 32, got {self.patch_px}")

    @property
    def gradient(self) -> bool:
        return PRESETS[self.preset][0]

    @property
    def attention(self) -> bool:
        return PRESETS[self.preset][1]


def build_generator(s: TrainSettings):
    from partpose.realism.networks import ResnetGenerator

    return ResnetGenerator(s.ngf, s.blocks, attention=s.attention)


def load_generator(run: Path):
    """The sim->real generator ``G`` of a finished (or checkpointed) run, in eval mode, and its settings."""
    import torch

    run = Path(run)
    path = run / "generator.pt" if (run / "generator.pt").exists() else run / "checkpoint.pt"
    if not path.exists():
        raise InputError(f"{run}: no generator.pt or checkpoint.pt (not a realism run folder)")
    ck = torch.load(path, map_location="cpu", weights_only=False)
    s = TrainSettings(**ck["settings"])
    g = build_generator(s)
    g.load_state_dict(ck["G"])
    return g.eval(), s


class Trainer:
    def __init__(self, settings: TrainSettings, synthetic: list[np.ndarray], synth_boxes, real: list[np.ndarray],
                 run: Path):
        import torch

        from partpose.realism.losses import ImagePool
        from partpose.realism.networks import PatchDiscriminator, init_weights
        from partpose.realism.patches import PatchSampler

        torch.set_num_threads(settings.threads)
        torch.manual_seed(settings.seed)
        self.s, self.run, self.torch = settings, Path(run), torch
        s = settings
        self.G, self.F = build_generator(s), build_generator(s)
        self.Dx, self.Dy = PatchDiscriminator(s.ndf), PatchDiscriminator(s.ndf)
        for m in (self.G, self.F, self.Dx, self.Dy):
            init_weights(m)
        self.opt_g = torch.optim.Adam([*self.G.parameters(), *self.F.parameters()], s.lr, betas=(0.5, 0.999))
        self.opt_d = torch.optim.Adam([*self.Dx.parameters(), *self.Dy.parameters()], s.lr, betas=(0.5, 0.999))
        self.pool_x, self.pool_y = ImagePool(seed=s.seed), ImagePool(seed=s.seed + 1)
        self.sx = PatchSampler(synthetic, synth_boxes, s.patch_px, seed=s.seed)
        self.sy = PatchSampler(real, [[] for _ in real], s.patch_px, seed=s.seed + 1)
        # fixed samples for the contact sheet (twice the patch size, own seeds)
        big = min(2 * s.patch_px, *(min(im.shape[:2]) for im in synthetic + real)) // 4 * 4
        self.sheet_x = torch.from_numpy(PatchSampler(synthetic, synth_boxes, big, seed=99, box_fraction=1).batch(4))
        self.sheet_y = torch.from_numpy(PatchSampler(real, [[] for _ in real], big, seed=98).batch(4))
        self.step, self.elapsed_s, self.history = 0, 0.0, []
        ck = self.run / "checkpoint.pt"
        if ck.exists():
            self._resume(ck)

    # ---- checkpoints --------------------------------------------------------------------------------------------
    def _state(self) -> dict:
        return {"settings": dataclasses.asdict(self.s), "G": self.G.state_dict(), "F": self.F.state_dict(),
                "Dx": self.Dx.state_dict(), "Dy": self.Dy.state_dict(), "opt_g": self.opt_g.state_dict(),
                "opt_d": self.opt_d.state_dict(), "step": self.step, "elapsed_s": self.elapsed_s,
                "rng": [self.sx.rng.bit_generator.state, self.sy.rng.bit_generator.state]}

    def _resume(self, path: Path) -> None:
        ck = self.torch.load(path, map_location="cpu", weights_only=False)
        if ck["settings"]["preset"] != self.s.preset:
            raise InputError(f"{path}: run was trained with preset {ck['settings']['preset']!r}, not {self.s.preset!r}")
        for name in ("G", "F", "Dx", "Dy", "opt_g", "opt_d"):
            getattr(self, name).load_state_dict(ck[name])
        self.step, self.elapsed_s = ck["step"], ck["elapsed_s"]
        self.sx.rng.bit_generator.state, self.sy.rng.bit_generator.state = ck["rng"]

    def save(self, final: bool = False) -> None:
        torch = self.torch
        self.run.mkdir(parents=True, exist_ok=True)
        tmp = self.run / "checkpoint.pt.tmp"
        torch.save(self._state(), tmp)
        tmp.replace(self.run / "checkpoint.pt")
        if final:
            tmp = self.run / "generator.pt.tmp"
            torch.save({"settings": dataclasses.asdict(self.s), "G": self.G.state_dict()}, tmp)
            tmp.replace(self.run / "generator.pt")

    # ---- one optimisation step ----------------------------------------------------------------------------------
    def train_step(self, x, y) -> dict:
        from partpose.realism.losses import cycle_loss, gradient_loss, lsgan_loss

        s = self.s
        for d in (self.Dx, self.Dy):
            d.requires_grad_(False)
        fake_y, fake_x = self.G(x), self.F(y)
        rec_x, rec_y = self.F(fake_y), self.G(fake_x)
        adv = lsgan_loss(self.Dy(fake_y), True) + lsgan_loss(self.Dx(fake_x), True)
        cyc = cycle_loss(x, rec_x) + cycle_loss(y, rec_y)
        loss = adv + s.lambda_cyc * cyc
        logs = {"adv": adv.item(), "cyc": cyc.item()}
        if s.lambda_id > 0:
            idt = (self.G(y) - y).abs().mean() + (self.F(x) - x).abs().mean()
            loss = loss + s.lambda_id * idt
            logs["idt"] = idt.item()
        if s.gradient:
            grad = gradient_loss(x, fake_y, s.alpha_grad) + gradient_loss(y, fake_x, s.alpha_grad)
            loss = loss + grad
            logs["grad"] = grad.item()
        self.opt_g.zero_grad(set_to_none=True)
        loss.backward()
        self.opt_g.step()
        for d in (self.Dx, self.Dy):
            d.requires_grad_(True)
        px, py = self.pool_x.query(fake_x), self.pool_y.query(fake_y)
        ld = 0.5 * (lsgan_loss(self.Dy(y), True) + lsgan_loss(self.Dy(py), False)
                    + lsgan_loss(self.Dx(x), True) + lsgan_loss(self.Dx(px), False))
        self.opt_d.zero_grad(set_to_none=True)
        ld.backward()
        self.opt_d.step()
        logs["d"] = ld.item()
        return logs

    def contact_sheet(self) -> np.ndarray:
        """Rows: synthetic | G(synthetic) | F(G(synthetic)); real | F(real) | G(F(real)). (H, W, 3) uint8."""
        with self.torch.no_grad():
            self.G.eval(), self.F.eval()
            gx = self.G(self.sheet_x)
            fy = self.F(self.sheet_y)
            rows = [self.sheet_x, gx, self.F(gx), self.sheet_y, fy, self.G(fy)]
            self.G.train(), self.F.train()

        def tile(t):
            a = ((t.clamp(-1, 1) + 1) * 127.5).round().byte().permute(0, 2, 3, 1).numpy()
            return np.concatenate(list(a), axis=1)

        return np.concatenate([tile(r) for r in rows], axis=0)

    # ---- the loop -----------------------------------------------------------------------------------------------
    def fit(self, progress: bool = True) -> dict:
        from tqdm import tqdm

        torch, s = self.torch, self.s
        budget = s.minutes * 60.0
        self.run.mkdir(parents=True, exist_ok=True)
        log = (self.run / "log.jsonl").open("a")
        bar = tqdm(total=round(budget), initial=min(round(self.elapsed_s), round(budget)), unit="s", disable=not progress,
                   desc=f"realism {s.preset}")
        last_ck = last_sheet = time.perf_counter()
        t_prev = time.perf_counter()
        logs: dict = {}
        while self.elapsed_s < budget:
            x = torch.from_numpy(self.sx.batch(s.batch))
            y = torch.from_numpy(self.sy.batch(s.batch))
            logs = self.train_step(x, y)
            self.step += 1
            now = time.perf_counter()
            self.elapsed_s += now - t_prev
            bar.update(min(round(self.elapsed_s), round(budget)) - bar.n)
            t_prev = now
            if self.step % 10 == 0:
                bar.set_postfix({k: f"{v:.3f}" for k, v in logs.items()})
                log.write(json.dumps({"step": self.step, "elapsed_s": round(self.elapsed_s, 2), **logs}) + "\n")
            if now - last_sheet > s.sample_s:
                write_image_atomic(self.run / "samples.png", self.contact_sheet())
                last_sheet = time.perf_counter()
            if now - last_ck > s.checkpoint_s:
                self.save()
                last_ck = time.perf_counter()
            t_prev = time.perf_counter()  # sheets and checkpoints do not count against the budget
        bar.close()
        log.close()
        write_image_atomic(self.run / "samples.png", self.contact_sheet())
        self.save(final=True)
        summary = {"preset": s.preset, "steps": self.step, "elapsed_s": round(self.elapsed_s, 1),
                   "patches_seen": self.step * s.batch, "last_losses": logs, "settings": dataclasses.asdict(s)}
        write_json_atomic(self.run / "run.json", summary)
        return summary
