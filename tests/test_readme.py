"""The README's Python examples run as written (from the repository root, as a user of the checkout would)."""

import re
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
BLOCKS = re.findall(r"```python\n(.*?)```", (ROOT / "README.md").read_text(), flags=re.S)


def test_the_readme_has_examples():
    assert len(BLOCKS) >= 3


def test_the_readme_examples_run(monkeypatch):
    monkeypatch.chdir(ROOT)
    ns = {}
    for block in BLOCKS:
        exec(compile(block, "README.md", "exec"), ns)  # noqa: S102 - our own documentation
    # the first example's held-out error after calibration is far below the initial 16 mm, above the floor
    err = float(ns["error"].mean())
    assert 5e-5 < err < 5e-4
    assert bool(ns["fit"].success.all())
    assert ns["report"].rank == 27
    summary = ns["evaluate"](ns["cal"], ns["read_measurements"](
        "ipa:data/real/ipa_ur10/Series_B/measurements_joint_configurations.csv")).summary()
    assert summary["position_mean_mm"] < 1.45  # geometric, trained on C, B with no refit (data sheet: 1.41)
