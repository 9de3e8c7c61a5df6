"""Write the pictures of docs/looks/: one rendered frame of the small cell at φ = 0.72 in each particle look.

Run from the repository's root: ``.venv/bin/python docs/make_looks.py``. Each picture is the top-left 256 × 256
pixels of frame 0 of the 512 × 512 movie, 8 bit, with the scene's default noise; ``*_effects.png`` adds the
illumination, the plate's texture and motion blur.
"""

from __future__ import annotations

from pathlib import Path

import cv2

from synthetic.render import Camera, frame_inputs
from synthetic.scene import load_scene
from synthetic.simulate import simulate

ROOT = Path(__file__).resolve().parents[1]
OUT = ROOT / "docs" / "looks"
CROP = (slice(0, 256), slice(0, 256))


def main() -> None:
    OUT.mkdir(parents=True, exist_ok=True)
    base = ["particles.phi=0.72", "run.frames=2"]
    scene = load_scene(ROOT / "configs" / "scenes" / "small.toml", overrides=base)
    truth = simulate(scene).truth
    variants = {
        "disk": ['camera.look="disk"'],
        "gaussian": ['camera.look="gaussian"'],
        "specular": ['camera.look="specular"'],
        "disk_effects": [
            'camera.look="disk"',
            "effects.illumination=true",
            "effects.background=true",
            "effects.motion_blur=true",
        ],
    }
    for name, sets in variants.items():
        looked = load_scene(ROOT / "configs" / "scenes" / "small.toml", overrides=[*base, *sets])
        camera = Camera(looked)
        _, inputs = frame_inputs(truth, looked)
        image = camera.digitize(camera.expected(inputs[0]), 0)
        cv2.imwrite(str(OUT / f"{name}.png"), image[CROP])
        print(f"wrote {OUT / f'{name}.png'}")


if __name__ == "__main__":
    main()
