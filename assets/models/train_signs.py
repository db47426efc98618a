"""Train the traffic-sign classifier on signs drawn in code and export it to ONNX.

    python assets/models/train_signs.py            # ~35 min on 2 CPU cores
    python assets/models/train_signs.py --epochs 2 --out /tmp/signs   # a quick try

Needs torch, kornia and Pillow (``pip install -e .[train]``) and the DejaVu and
Liberation TrueType fonts (Debian ``fonts-dejavu-core fonts-liberation``); without them
only OpenCV's Hershey faces are used. Nothing is downloaded.

Data: every sample is drawn here (:mod:`twin.synth.sign_art`): a plate of one of the
classes of :data:`twin.synth.sign_art.SIGN_CLASSES`, in one of several fonts, tints and
stroke widths, with or without the white rim of European signs, pasted on a procedural
background (sky, foliage, façades, road, noise) at the size and offset a proposal box
leaves it (sign 0.6-0.92 of the crop), often on its post and with a second sign of the
post in the margin, then, with kornia, warped (foreshortening, shear, rotation), lit (brightness,
contrast, gamma, saturation, hue), blurred (defocus, motion), noised, JPEG-compressed and
brought down to 14-32 px and back. The
"background" class is what proposals are when they are no sign: plain background,
tail-light-like red blobs, coloured panels, windows in façades, boards with writing, and
signs seen only in part (too far off
centre or too large for the crop), so a box that cuts a sign is not read as one. No real
image is used: the crops in ``../shared/data/gtsrb`` and ``gtsdb`` are for evaluation.

Output: ``signs-cnn.onnx`` (input ``crops`` float32 ``(N, 3, 32, 32)`` BGR 0..255; output
``probs`` ``(N, K)`` in the order of ``classes`` in ``signs-cnn.json``) and
``signs-cnn.json`` (classes, sha256, the versions and settings that made it).
"""

from __future__ import annotations

import argparse
import hashlib
import json
import math
import platform
import sys
import time
from pathlib import Path

import cv2
import kornia
import kornia.augmentation as K
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from twin.synth.sign_art import SIGN_CLASSES, Style, draw  # noqa: E402

SIZE = 32  # network input, px
CANVAS = 48  # crops are composed at this size, then augmented and resized to SIZE
FONTS = ["/usr/share/fonts/truetype/dejavu/DejaVuSansCondensed-Bold.ttf",
         "/usr/share/fonts/truetype/liberation/LiberationSansNarrow-Bold.ttf",
         "/usr/share/fonts/truetype/dejavu/DejaVuSans-Bold.ttf",
         "/usr/share/fonts/truetype/liberation/LiberationSans-Bold.ttf",
         "/usr/share/fonts/truetype/dejavu/DejaVuSansCondensed.ttf"]
HERSHEY = [cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX]
END_VALUES = (None, 30, 40, 50, 60, 70, 80, 100, 120)


def templates(per_class: int, rng: np.random.Generator) -> dict[int, list[tuple[np.ndarray, np.ndarray]]]:
    """``per_class`` drawings of each sign class at 64 px, in varied fonts and wear."""
    fonts = [f for f in FONTS if Path(f).exists()] + HERSHEY
    names = list(SIGN_CLASSES)
    out: dict[int, list] = {}
    for i, name in enumerate(names):
        if name == "background":
            continue
        out[i] = []
        for _ in range(per_class):
            tint = tuple(float(x) for x in rng.uniform(0.8, 1.1, 3))
            style = Style(font=fonts[int(rng.integers(len(fonts)))], tint=tint, stroke=float(rng.uniform(0.8, 1.25)),
                          rim=float(rng.uniform(0.0, 0.07)) if rng.random() < 0.6 else 0.0)
            ev = END_VALUES[int(rng.integers(len(END_VALUES)))]
            out[i].append(draw(name, 64, style, rng, end_value=ev))
    return out


def background(rng: np.random.Generator, n: int = CANVAS) -> np.ndarray:
    """A procedural patch of what surrounds signs: sky, foliage, façades, road, noise."""
    kind = int(rng.integers(5))
    base = rng.uniform(20, 230, 3)
    if kind == 0:  # sky / flat wall: a smooth gradient
        g = np.linspace(0, 1, n)[:, None, None] * rng.uniform(-60, 60, 3)
        img = base + g + np.zeros((n, n, 3))
    elif kind == 1:  # foliage: blurred coloured noise
        noise = rng.normal(0, 1, (n // 4 + 1, n // 4 + 1, 3)).astype(np.float32)
        noise = cv2.resize(noise, (n, n), interpolation=cv2.INTER_CUBIC)
        img = np.array([40, 90, 50]) * rng.uniform(0.5, 1.5) + noise * rng.uniform(10, 50)
    elif kind == 2:  # façade: rectangles
        img = np.zeros((n, n, 3)) + base
        for _ in range(int(rng.integers(2, 8))):
            x0, y0 = rng.integers(0, n, 2)
            x1, y1 = x0 + rng.integers(3, n), y0 + rng.integers(3, n)
            cv2.rectangle(img, (int(x0), int(y0)), (int(x1), int(y1)), rng.uniform(0, 255, 3).tolist(), -1)
    elif kind == 3:  # road / asphalt with a line
        img = np.zeros((n, n, 3)) + rng.uniform(60, 140) + rng.normal(0, 8, (n, n, 1))
        if rng.random() < 0.5:
            x = int(rng.integers(n))
            cv2.line(img, (x, 0), (x + int(rng.integers(-20, 20)), n), (220, 220, 220), int(rng.integers(1, 5)))
    else:  # fine noise of any colour
        img = base + rng.normal(0, rng.uniform(5, 40), (n, n, 3))
    return np.clip(img, 0, 255).astype(np.uint8)


def distractor(rng: np.random.Generator, img: np.ndarray) -> None:
    """Things proposals find that are not signs: red lamps, coloured panels, discs of one
    colour, windows in a façade, shop boards with writing."""
    n = img.shape[0]
    col = [(40, 30, 200), (160, 80, 20), (20, 190, 240), (235, 235, 235), (30, 30, 120)][int(rng.integers(5))]
    c = (int(rng.integers(n // 4, 3 * n // 4)), int(rng.integers(n // 4, 3 * n // 4)))
    r = int(rng.integers(n // 8, n // 2))
    pick = int(rng.integers(6))
    if pick == 0:
        cv2.rectangle(img, (c[0] - r, c[1] - r // 2), (c[0] + r, c[1] + r // 2), col, -1, cv2.LINE_AA)
    elif pick == 1:
        cv2.ellipse(img, c, (r, int(r * rng.uniform(0.3, 1.0))), float(rng.uniform(0, 180)), 0, 360, col, -1,
                    cv2.LINE_AA)
    elif pick == 2:  # a ring with nothing sign-like inside (wheels, lamps)
        cv2.circle(img, c, r, col, max(1, r // 4), cv2.LINE_AA)
    elif pick == 3:  # a red tail lamp on a dark body
        cv2.rectangle(img, (0, c[1] - r), (n, c[1] + r), (30, 30, 30), -1)
        cv2.rectangle(img, (c[0] - r, c[1] - r // 3), (c[0], c[1] + r // 3), (30, 30, 210), -1)
    elif pick == 4:  # windows in a light or dark façade
        wall = float(rng.uniform(150, 240)) if rng.random() < 0.6 else float(rng.uniform(30, 90))
        img[:] = np.uint8(wall)
        w, h, gap = int(rng.integers(4, 14)), int(rng.integers(6, 18)), int(rng.integers(2, 8))
        glass = float(rng.uniform(10, 80)) if wall > 120 else float(rng.uniform(140, 230))
        ox, oy = int(rng.integers(0, w + gap)), int(rng.integers(0, h + gap))
        for x in range(-ox, n, w + gap):
            for y in range(-oy, n, h + gap):
                cv2.rectangle(img, (x, y), (x + w, y + h), (glass, glass, glass), -1)
    else:  # a light board with dark writing (shop signs, notices): not a traffic sign
        x0, y0 = int(rng.integers(0, n // 3)), int(rng.integers(0, n // 3))
        x1, y1 = int(rng.integers(2 * n // 3, n)), int(rng.integers(2 * n // 3, n))
        board = rng.uniform(170, 245, 3).tolist()
        cv2.rectangle(img, (x0, y0), (x1, y1), board, -1)
        letters = "ABCDEFGHKLMNOPRSTUVW0123456789"
        for row in range(int(rng.integers(1, 4))):
            word = "".join(letters[int(rng.integers(len(letters)))] for _ in range(int(rng.integers(2, 7))))
            y = y0 + (row + 1) * (y1 - y0) // 4
            cv2.putText(img, word, (x0 + 2, y), cv2.FONT_HERSHEY_SIMPLEX, float(rng.uniform(0.2, 0.45)),
                        rng.uniform(0, 90, 3).tolist(), 1, cv2.LINE_AA)


def paste(img: np.ndarray, plate: np.ndarray, alpha: np.ndarray, size: float, cx: float, cy: float) -> None:
    """Alpha-blend ``plate`` scaled to ``size`` px centred on (cx, cy) into ``img``, in place."""
    s = size / plate.shape[0]
    M = np.array([[s, 0, cx - s * plate.shape[1] / 2], [0, s, cy - s * plate.shape[0] / 2]], np.float32)
    n = img.shape[0]
    p = cv2.warpAffine(plate, M, (n, n), flags=cv2.INTER_AREA if s < 1 else cv2.INTER_LINEAR)
    a = cv2.warpAffine(alpha, M, (n, n), flags=cv2.INTER_LINEAR)[..., None]
    img[:] = (p * a + img * (1 - a)).astype(np.uint8)


def sample(rng: np.random.Generator, bank: dict, bg_share: float) -> tuple[np.ndarray, int]:
    """One CANVAS-px crop and its class index."""
    img = background(rng)
    n = CANVAS
    if rng.random() < bg_share:
        pick = rng.random()
        if pick < 0.45:
            distractor(rng, img)
        elif pick < 0.75:  # a sign seen in part: too far off centre or too big for the crop
            k = list(bank)[int(rng.integers(len(bank)))]
            plate, a = bank[k][int(rng.integers(len(bank[k])))]
            if rng.random() < 0.5:
                size = n * rng.uniform(0.6, 0.9)
                ang = rng.uniform(0, 2 * math.pi)
                off = size * rng.uniform(0.6, 1.0)
                paste(img, plate, a, size, n / 2 + off * math.cos(ang), n / 2 + off * math.sin(ang))
            else:
                size = n * rng.uniform(2.2, 3.5)
                paste(img, plate, a, size, n / 2 + rng.uniform(-0.3, 0.3) * size, n / 2 + rng.uniform(-0.3, 0.3) * size)
        return img, 0
    k = list(bank)[int(rng.integers(len(bank)))]
    plate, a = bank[k][int(rng.integers(len(bank[k])))]
    size = n * rng.uniform(0.6, 0.92)
    jit = 0.07 * size
    cx, cy = n / 2 + rng.uniform(-jit, jit), n / 2 + rng.uniform(-jit, jit)
    if rng.random() < 0.5:  # the post it stands on
        half = size * rng.uniform(0.03, 0.07)
        grey = float(rng.uniform(60, 170))
        cv2.rectangle(img, (round(cx - half), round(cy)), (round(cx + half), n), (grey, grey, grey), -1)
    if rng.random() < 0.3:  # a second sign on the same post, seen in the margin above or below
        k2 = list(bank)[int(rng.integers(len(bank)))]
        p2, a2 = bank[k2][int(rng.integers(len(bank[k2])))]
        paste(img, p2, a2, size * rng.uniform(0.8, 1.1), cx, cy + (1 if rng.random() < 0.5 else -1) * size * 1.05)
    paste(img, plate, a, size, cx, cy)
    return img, k


def batch(rng: np.random.Generator, bank: dict, count: int, bg_share: float) -> tuple[torch.Tensor, torch.Tensor]:
    xs, ys = zip(*(sample(rng, bank, bg_share) for _ in range(count)))
    x = torch.from_numpy(np.stack(xs)).permute(0, 3, 1, 2).float() / 255.0
    return x, torch.tensor(ys)


def augmenter() -> nn.Module:
    return nn.Sequential(
        # a sign seen from the side is narrower (x scale) and sheared; the border is
        # reflected, not black, as a crop of a real image never has black corners
        K.RandomAffine(degrees=10, scale=(0.7, 1.08, 0.92, 1.08), shear=8, p=0.8, padding_mode="reflection"),
        K.ColorJitter(brightness=0.5, contrast=0.6, saturation=0.6, hue=0.03, p=0.9),
        K.RandomGamma(gamma=(0.4, 2.5), p=0.6),
        K.RandomGaussianBlur((5, 5), (0.1, 1.0), p=0.3),
        K.RandomMotionBlur(3, 25.0, 0.5, p=0.15),
        K.RandomGaussianNoise(std=0.02, p=0.5),
        K.RandomJPEG(jpeg_quality=(30.0, 95.0), p=0.4),
    )


def lowres(x: torch.Tensor, rng: np.random.Generator) -> torch.Tensor:
    """The batch brought down to 14-32 px and back up to SIZE: how far signs look."""
    out = F.interpolate(x, size=(SIZE, SIZE), mode="area")
    r = int(rng.integers(14, SIZE + 1))
    if r < SIZE:
        out = F.interpolate(F.interpolate(out, size=(r, r), mode="area"), size=(SIZE, SIZE), mode="bilinear",
                            align_corners=False)
    return out


def block(i: int, o: int) -> nn.Module:
    return nn.Sequential(nn.Conv2d(i, o, 3, padding=1, bias=False), nn.BatchNorm2d(o), nn.ReLU(inplace=True),
                         nn.Conv2d(o, o, 3, padding=1, bias=False), nn.BatchNorm2d(o), nn.ReLU(inplace=True),
                         nn.MaxPool2d(2))


class Net(nn.Module):
    """Per-crop contrast normalisation (one mean and spread over all channels, so the
    colours keep their ratios), one conv layer and two conv blocks, two dense layers."""

    def __init__(self, classes: int):
        super().__init__()
        first = nn.Sequential(nn.Conv2d(3, 24, 3, padding=1, bias=False), nn.BatchNorm2d(24), nn.ReLU(inplace=True),
                              nn.MaxPool2d(2))
        self.body = nn.Sequential(first, block(24, 48), block(48, 96))
        self.head = nn.Sequential(nn.Flatten(), nn.Linear(96 * 16, 192), nn.ReLU(inplace=True), nn.Dropout(0.3),
                                  nn.Linear(192, classes))

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # x: (N, 3, 32, 32) in 0..1
        m = x.mean(dim=(1, 2, 3), keepdim=True)
        s = x.std(dim=(1, 2, 3), keepdim=True) + 0.02
        return self.head(self.body((x - m) / s))


class Deployed(nn.Module):
    """The exported graph: BGR 0..255 in, class probabilities out."""

    def __init__(self, net: Net):
        super().__init__()
        self.net = net

    def forward(self, crops: torch.Tensor) -> torch.Tensor:
        return torch.softmax(self.net(crops / 255.0), dim=1)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--epochs", type=int, default=12)
    ap.add_argument("--per-epoch", type=int, default=25000, help="samples drawn per epoch")
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--bg-share", type=float, default=0.3, help="share of background samples")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent)
    args = ap.parse_args()

    torch.set_num_threads(2)
    torch.manual_seed(args.seed)
    rng = np.random.default_rng(args.seed)
    t0 = time.time()
    bank = templates(60, rng)
    print(f"{sum(map(len, bank.values()))} plates drawn in {time.time() - t0:.0f} s", flush=True)
    names = list(SIGN_CLASSES)
    net = Net(len(names))
    aug = augmenter()
    steps = args.epochs * (args.per_epoch // args.batch)
    opt = torch.optim.AdamW(net.parameters(), lr=2e-3, weight_decay=1e-4)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, max_lr=3e-3, total_steps=steps, pct_start=0.15)
    loss_fn = nn.CrossEntropyLoss(label_smoothing=0.05)
    val_rng = np.random.default_rng(args.seed + 1000)
    xv, yv = batch(val_rng, bank, 2000, args.bg_share)
    with torch.no_grad():
        xv = lowres(aug(xv), val_rng)
    step = 0
    for epoch in range(args.epochs):
        net.train()
        total, correct, seen = 0.0, 0, 0
        for _ in range(args.per_epoch // args.batch):
            x, y = batch(rng, bank, args.batch, args.bg_share)
            with torch.no_grad():
                x = lowres(aug(x), rng)
            logits = net(x)
            loss = loss_fn(logits, y)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            step += 1
            total += float(loss) * len(y)
            correct += int((logits.argmax(1) == y).sum())
            seen += len(y)
        net.eval()
        with torch.no_grad():
            acc = float((net(xv).argmax(1) == yv).float().mean())
        print(f"epoch {epoch + 1}/{args.epochs}: loss {total / seen:.3f}, train acc {correct / seen:.3f}, "
              f"synthetic val acc {acc:.3f} ({time.time() - t0:.0f} s)", flush=True)

    args.out.mkdir(parents=True, exist_ok=True)
    onnx_path = args.out / "signs-cnn.onnx"
    model = Deployed(net).eval()
    torch.onnx.export(model, torch.zeros(1, 3, SIZE, SIZE), str(onnx_path), input_names=["crops"],
                      output_names=["probs"], dynamic_axes={"crops": {0: "n"}, "probs": {0: "n"}}, opset_version=17,
                      dynamo=False)
    digest = hashlib.sha256(onnx_path.read_bytes()).hexdigest()
    meta = {
        "model": "twin sign classifier (small CNN, 32x32 BGR crops)",
        "onnx_file": onnx_path.name,
        "onnx_sha256": digest,
        "onnx_size_bytes": onnx_path.stat().st_size,
        "input": {"name": "crops", "shape": ["n", 3, SIZE, SIZE], "layout": "BGR", "range": [0, 255],
                  "crop": "the proposal box grown by 15 % of its size on each side, squared"},
        "output": {"name": "probs", "shape": ["n", len(names)]},
        "classes": names,
        "kinds": {n: {"kind": k, "value": v, "unit": u} for n, (k, v, u) in SIGN_CLASSES.items()},
        "training": {"script": "assets/models/train_signs.py", "data": "signs drawn in code (twin/synth/sign_art.py), "
                     "no real images", "epochs": args.epochs, "per_epoch": args.per_epoch, "batch": args.batch,
                     "bg_share": args.bg_share, "seed": args.seed, "synthetic_val_acc": round(acc, 4),
                     "seconds": round(time.time() - t0), "fonts": [Path(f).name for f in FONTS if Path(f).exists()],
                     "torch": torch.__version__, "kornia": kornia.__version__, "numpy": np.__version__,
                     "opencv": cv2.__version__, "python": platform.python_version()},
        "license": "Apache-2.0 (this project); fonts used only to draw training images: DejaVu (Bitstream Vera "
                   "licence), Liberation (SIL OFL 1.1)",
    }
    (args.out / "signs-cnn.json").write_text(json.dumps(meta, indent=2) + "\n")
    print(f"wrote {onnx_path} ({digest[:12]})")


if __name__ == "__main__":
    main()
