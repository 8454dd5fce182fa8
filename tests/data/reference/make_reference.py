"""Regenerate ``rod_0p6s.npz``: the cached Cosserat-rod reference the fast tests render from.

Run from the repository root with the ``reference`` extra installed:
``python tests/data/reference/make_reference.py``. The rod is PyElastica's
(100 elements, undamped) for the default WhipSpec; every other node is kept
(51 nodes, 20 mm apart, float32) and 2400 samples per second, to stay small.
"""

from pathlib import Path

import numpy as np

from pipeline.config import WhipSpec
from pipeline.reference import ReferenceParams, compute_reference, motion_to_arrays

OUT = Path(__file__).with_name("rod_0p6s.npz")


def main() -> None:
    motion = compute_reference(
        WhipSpec(), ReferenceParams(duration_s=0.6, output_rate_hz=2400.0, backend="pyelastica")
    )
    arrays = motion_to_arrays(motion)
    arrays["nodes_m"] = arrays["nodes_m"][:, ::2].astype(np.float32)  # 20 um is far below a pixel
    arrays["node_s_m"] = arrays["node_s_m"][::2]
    np.savez_compressed(OUT, **arrays)
    print(f"wrote {OUT} ({OUT.stat().st_size / 1e3:.0f} kB)")


if __name__ == "__main__":
    main()
