"""``twin synth``: procedural synthetic stereo driving sequences with exact ground truth.

Output folder layout::

    left/NNNNNN.png  right/NNNNNN.png   rectified stereo pair (right = left moved +baseline)
    truth/NNNNNN.json                   the exact twin.schema.Frame of each frame
    calib.yaml                          twin calibration (camera, mounting, stereo baseline)
    synth.json                          generator metadata (written last: the run is complete)

Modules: :mod:`.world` (scenario and truth as pure functions of seed and time),
:mod:`.mesh` (low-poly models, projection), :mod:`.ground` and :mod:`.textures` (procedural
ground, sky, textures), :mod:`.render` (the rasteriser).
"""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

from ..calib import save as save_calibration
from ..io import write_image, write_json
from .render import Renderer
from .world import (BASELINE, FPS, GENERATOR_VERSION, PRESETS, Preset, Scenario, calibration, get_preset,
                    right_camera)

__all__ = ["synthesize", "Scenario", "Renderer", "PRESETS", "Preset", "calibration", "right_camera",
           "GENERATOR_VERSION", "FPS", "frame_name"]


def frame_name(index: int) -> str:
    return f"{index:06d}"


def synthesize(out: Path, frames: int = 60, seed: int = 0, preset: str = "small",
               progress: bool = False, cones: bool = False, markings: bool = False) -> Path:
    """Render ``frames`` stereo frames of the seeded scenario into ``out`` with their truth.

    Deterministic: the same arguments give byte-identical files. Frames are rendered and
    written one by one (memory does not grow with ``frames``); the left and right images
    render in parallel threads.
    """
    if frames < 0:
        raise ValueError(f"frames must be >= 0, got {frames}")
    p = get_preset(preset)
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    scenario = Scenario(seed, p.name, cones=cones, markings=markings)
    calib = scenario.calibration
    save_calibration(calib, out / "calib.yaml")
    left = Renderer(calib.camera, scenario)
    right = Renderer(right_camera(calib), scenario)

    def work(renderer, state, path, labels=False):
        out = renderer.render(state, labels=labels)
        img, visible = out if labels else (out, None)
        write_image(path, img)
        return visible

    it = range(frames)
    if progress:
        from tqdm import tqdm

        it = tqdm(it, desc=f"synth {p.name} seed {seed}", unit="frame")
    with ThreadPoolExecutor(max_workers=2) as pool:
        for i in it:
            name = frame_name(i)
            state = scenario.state(i)
            jobs = [pool.submit(work, left, state, out / "left" / f"{name}.png", True),
                    pool.submit(work, right, state, out / "right" / f"{name}.png")]
            frame = scenario.truth(state, image=f"left/{name}.png", visible=jobs[0].result())
            write_json(out / "truth" / f"{name}.json", frame.model_dump(mode="json"))
            jobs[1].result()
    write_json(out / "synth.json", {
        "generator": "twin.synth", "generator_version": GENERATOR_VERSION, "seed": int(seed),
        "preset": p.name, "frames": int(frames), "fps": FPS, "width": p.width, "height": p.height,
        "baseline": BASELINE, "road": {"curvature": scenario.road.curvature,
                                       "lanes_left": scenario.road.lanes_left},
        "speed_unit": scenario.unit, **({"cones": True} if cones else {}), **({"markings": True} if markings else {}),
    })
    return out
