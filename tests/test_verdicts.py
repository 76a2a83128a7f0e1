"""No stability verdict hinges on rounding: gains perturbed by 1e-12 relative give the same counts.

The cells are those whose verdicts flipped with rounding before the QP layer was exact:
medium-noisy TSID-Flex-K, gain sets 3 and 4, over the default 20 noise seeds (a 1e-15 change
of the gain file, or another machine's LAPACK, changed which seeds failed). The full-grid
version of this check is ``viscobal reproduce --gain-scale 1.000000000001`` (closing note).
"""

from eval.analysis import aggregate, stability_table
from eval.grid import DEFAULT_SEEDS, RunSpec
from eval.runner import run_grid

CELLS = [("medium-noisy", "tsid-flex-k", 3), ("medium-noisy", "tsid-flex-k", 4)]


def _points(tmp_path, gain_scale):
    specs = [RunSpec(c, ctrl, g, seed, gain_scale=gain_scale) for c, ctrl, g in CELLS for seed in DEFAULT_SEEDS]
    sweep = run_grid(specs, tmp_path / f"x{gain_scale!r}", jobs=2, progress=False)
    return aggregate(sweep.rows)


def test_a_1e12_gain_perturbation_changes_no_count(tmp_path):
    designed, perturbed = _points(tmp_path, 1.0), _points(tmp_path, 1.0 + 1e-12)
    assert stability_table(designed) == stability_table(perturbed)
    for a, b in zip(designed, perturbed, strict=True):
        assert (a.gain_index, a.stable) == (b.gain_index, b.stable), (a, b)
