"""Usage: python docs/probes/prior_scale.py RUN_DIR [SCALE ...]  (default 1.0 0.9 0.8 0.7)

What a run's prior samples would score if codes were drawn from N(0, s^2 I) instead of N(0, I):
`mmgail eval`'s points protocol, same seed, with only the prior codes scaled (the precision samples,
S-MSE's samples and the shares all use them). s = 1 reproduces `mmgail eval`'s numbers. A probe
of whether the misses sit in the prior's tail, beyond the demonstrations' codes; it is not a
setting of the tool. Prints one JSON line per scale."""
import json, sys
import numpy as np
from learner.eval import evaluate as E

_part_rng = E.part_rng
scale = [1.0]


class _Scaled(np.random.Generator):
    """The prior part's generator (the same stream), its first standard_normal draw (the prior
    codes) multiplied by the scale; every later draw as it was."""

    def standard_normal(self, *a, **k):
        x = super().standard_normal(*a, **k)
        if getattr(self, "_first", True):
            self._first = False
            return x * scale[0]
        return x


def _patched(seed, part):
    rng = _part_rng(seed, part)
    return _Scaled(type(rng.bit_generator)(rng.bit_generator.seed_seq)) if part == "prior" else rng


E.part_rng = _patched
run = E.load_run(sys.argv[1])
scales = [float(s) for s in sys.argv[2:]] or [1.0, 0.9, 0.8, 0.7]
for s in scales:
    scale[0] = s
    r = E._evaluate_points(run, trajectories=None, samples=None, seed=0, figures_dir=None, log=lambda *a: None)
    keep = {k: r.get(k) for k in ("precision", "s_mse_x1e3", "min_mode_share", "mode_coverage", "precision_by_mode")}
    print(json.dumps({"scale": s, **keep}))
