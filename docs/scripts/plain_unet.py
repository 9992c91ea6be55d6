"""The plain network the world-model study compares against (docs/world-model.md), not a model
of the package: a 2-D bird's-eye-view U-Net with the height and the 3 observed frames as input
channels (GMO labels), the 6 output slots x 2 classes x height as output channels, weighted
cross-entropy annealed 5 -> 2 as cpu-forecast's, AdamW 2e-3 one-cycle, batch 1, one thread.  It
trains on the same small world as ``world_model_screen.py`` and is scored by the same pass.

    python docs/scripts/plain_unet.py STEPS
"""

import json
import sys
import time

import torch
import torch.nn.functional as F
from torch import nn

from occprophet.config import load_config
from occprophet.data import build_dataset, collate
from occprophet.data.batch import IGNORE_LABEL, observed_occupancy
from occprophet.evaluate import gmo_scores, score_sources

from world_model_screen import SMALL_WORLD

PAST, SLOTS = 3, 6


def block(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1), nn.GroupNorm(4, cout), nn.ReLU(),
                         nn.Conv2d(cout, cout, 3, padding=1), nn.GroupNorm(4, cout), nn.ReLU())


class PlainUNet(nn.Module):
    """batch -> {"occupancy": (B, 6, 2, X, Y, Z) logits}, as the package's models return."""

    def __init__(self, height: int, widths: tuple[int, int, int] = (48, 96, 192)) -> None:
        super().__init__()
        self.enc0, self.enc1 = block(PAST * height, widths[0]), block(widths[0], widths[1])
        self.enc2 = block(widths[1], widths[2])
        self.dec1, self.dec0 = block(widths[2] + widths[1], widths[1]), block(widths[1] + widths[0], widths[0])
        self.out = nn.Conv2d(widths[0], SLOTS * 2 * height, 1)

    def forward(self, batch: dict) -> dict[str, torch.Tensor]:
        gmo = (observed_occupancy(batch, PAST) == 1).float()                # (B, T, X, Y, Z)
        b, _, x, y, z = gmo.shape
        h0 = self.enc0(gmo.permute(0, 1, 4, 2, 3).reshape(b, PAST * z, x, y))
        h1 = self.enc1(F.max_pool2d(h0, 2))
        h2 = self.enc2(F.max_pool2d(h1, 2))
        u1 = self.dec1(torch.cat([F.interpolate(h2, scale_factor=2), h1], 1))
        u0 = self.dec0(torch.cat([F.interpolate(u1, scale_factor=2), h0], 1))
        logits = self.out(u0).view(b, SLOTS, 2, z, x, y).permute(0, 1, 2, 4, 5, 3)
        return {"occupancy": logits}


def main(steps: int) -> None:
    torch.set_num_threads(1)
    torch.manual_seed(0)
    cfg = load_config("cpu-forecast", SMALL_WORLD + ["data.num_workers=0"])
    net = PlainUNet(cfg.grid.label_shape[2])
    print("params", sum(p.numel() for p in net.parameters()))
    opt = torch.optim.AdamW(net.parameters(), 2e-3, weight_decay=0.01)
    schedule = torch.optim.lr_scheduler.OneCycleLR(opt, 2e-3, total_steps=steps, pct_start=0.05)
    train = build_dataset(cfg, "train")
    start = time.time()
    for step in range(steps):
        batch = collate([train[step % len(train)]])
        logits = net(batch)["occupancy"].transpose(1, 2)                   # (B, 2, 6, X, Y, Z)
        weight = torch.tensor([1.0, 5.0 + (2.0 - 5.0) * step / steps])
        loss = F.cross_entropy(logits, batch["occupancy"][:, -SLOTS:].long(), weight=weight,
                               ignore_index=IGNORE_LABEL)
        opt.zero_grad()
        loss.backward()
        opt.step()
        schedule.step()
        if step % 200 == 0:
            print(f"step {step} loss {loss.item():.4f} {time.time() - start:.0f} s", flush=True)
    train_s = time.time() - start
    _, metrics, _ = score_sources(cfg, ["model", "model-frozen-past"], "val", model=net)
    scores = {name: {k: round(v, 2) for k, v in gmo_scores(m).items()} for name, m in metrics.items()}
    print(json.dumps({"steps": steps, "train_s": round(train_s), **scores}))


if __name__ == "__main__":
    main(int(sys.argv[1]))
