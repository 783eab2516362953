"""The Python API: render a small synthetic scene, reconstruct it, evaluate it.

.venv/bin/python examples/reconstruct_api.py /tmp/groupmatch-example
"""

import sys
from pathlib import Path

import groupmatch


def main(work: Path) -> None:
    scene = groupmatch.synthesize(work / "scene", num_images=10, seed=1, size=(480, 360))
    config = groupmatch.load_config(None, {"features": {"type": "sift"}, "matcher": {"type": "nn"}})
    summary = groupmatch.reconstruct(scene / "images", work / "out", config, overwrite=True)
    print(f"registered {summary['registered']}/{summary['total']}")
    metrics = groupmatch.evaluate(work / "out" / "sparse" / "0", scene / "gt")
    print(f"median rotation error {metrics['rot_err_median_deg']:.3f} deg")
    print(f"AUC@5 {metrics['auc5']:.1f}")


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "/tmp/groupmatch-example"))
