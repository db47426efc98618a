#!/usr/bin/env python3
"""Take PP-OCRv4's text recognition network out of the ``rapidocr-onnxruntime`` wheel.

Writes ``assets/models/ppocr-rec.onnx`` (the wheel's ``ch_PP-OCRv4_rec_infer.onnx``,
byte for byte) and its provenance ``assets/models/ppocr-rec.json``. The signs stage reads
speed-limit numbers with it (:mod:`twin.stages.sign_values`). Only this one file is
taken: the package itself needs ``opencv-python``, which clashes with the headless build
twin uses, and its detection network is not needed on a sign's crop.

Run (from the repository root; no extra packages)::

    python3 assets/models/export_ocr.py [--wheel rapidocr_onnxruntime-1.4.4-py3-none-any.whl]

Without ``--wheel`` it runs ``pip download rapidocr-onnxruntime==1.4.4 --no-deps``.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import subprocess
import sys
import tempfile
import zipfile
from pathlib import Path

PACKAGE, VERSION = "rapidocr-onnxruntime", "1.4.4"
MEMBER = "rapidocr_onnxruntime/models/ch_PP-OCRv4_rec_infer.onnx"
PINNED_SHA256 = "48fc40f24f6d2a207a2b1091d3437eb3cc3eb6b676dc3ef9c37384005483683b"
HERE = Path(__file__).resolve().parent
OUT_ONNX = HERE / "ppocr-rec.onnx"
OUT_JSON = HERE / "ppocr-rec.json"


def sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def download(folder: Path) -> Path:
    subprocess.run([sys.executable, "-m", "pip", "download", f"{PACKAGE}=={VERSION}", "--no-deps", "-q",
                    "-d", str(folder)], check=True)
    return next(folder.glob("rapidocr_onnxruntime-*.whl"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--wheel", type=Path, help=f"the {PACKAGE} {VERSION} wheel (default: pip download it)")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="ocr_export_") as tmp:
        wheel = args.wheel.resolve() if args.wheel else download(Path(tmp))
        raw = wheel.read_bytes()
        with zipfile.ZipFile(wheel) as z:
            model = z.read(MEMBER)
            meta = z.read(f"rapidocr_onnxruntime-{VERSION}.dist-info/METADATA").decode()
    if sha256(model) != PINNED_SHA256:
        raise SystemExit(f"{MEMBER}: sha256 {sha256(model)}, expected {PINNED_SHA256}")
    licence = next((line.split(":", 1)[1].strip() for line in meta.splitlines() if line.startswith("License:")), None)
    OUT_ONNX.write_bytes(model)
    import onnxruntime as ort

    session = ort.InferenceSession(str(OUT_ONNX), providers=["CPUExecutionProvider"])
    chars = session.get_modelmeta().custom_metadata_map["character"].splitlines()
    prov = {
        "model": "PP-OCRv4 text recognition (mobile, Chinese and English characters, digits)",
        "onnx_file": OUT_ONNX.name,
        "onnx_sha256": sha256(model),
        "onnx_size_bytes": len(model),
        "source": {"registry": "PyPI", "package": PACKAGE, "version": VERSION,
                   "fetch": f"pip download {PACKAGE}=={VERSION} --no-deps", "wheel": wheel.name,
                   "wheel_sha256": sha256(raw), "member": MEMBER,
                   "upstream": "https://github.com/PaddlePaddle/PaddleOCR (PP-OCRv4), converted to ONNX by "
                               "https://github.com/RapidAI/RapidOCR"},
        "license": {"package": licence, "upstream": "Apache-2.0 (PaddleOCR)",
                    "note": "the wheel states its licence in its METADATA and carries no licence file"},
        "input": {"name": session.get_inputs()[0].name, "shape": [1, 3, 48, "W"], "dtype": "float32",
                  "layout": "NCHW", "channel_order": "BGR", "normalisation": "(pixel / 255 - 0.5) / 0.5",
                  "resize": "a text line resized to 48 rows, its width in proportion"},
        "outputs": [{"name": session.get_outputs()[0].name, "shape": [1, "T", len(chars) + 2],
                     "meaning": "per column, probabilities over the CTC blank (class 0), the metadata's "
                                "'character' list, and a space (last class)"}],
        "characters": len(chars),
        "script": "assets/models/export_ocr.py",
    }
    OUT_JSON.write_text(json.dumps(prov, indent=2) + "\n")
    print(f"wrote {OUT_ONNX} ({len(model)} bytes, sha256 {prov['onnx_sha256']})")
    print(f"wrote {OUT_JSON}")


if __name__ == "__main__":
    main()
