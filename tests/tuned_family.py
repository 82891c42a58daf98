"""Regenerate ``tests/data/tuned_family.txt``: the RMSE of every (rig, controller) of the
rig family tuned with the current tuner (:func:`ehra.tune.tune`) at a reduced budget, on
the rig-family test's scenario (0.5-rad 0.5-Hz sinusoid, 3 s, no disturbance). The
reference the defaults are held to in ``tests/test_rig_family.py``.

    EHRA_CACHE_DIR=... python tests/tuned_family.py [--rigs a,b] [--controllers pid,...] >> tests/data/tuned_family.txt

Settings (stated in the data file's header): budget 48, population 8, 2 training
scenarios of 3 s at 0.5 Hz, hifi plant, no acceptance runs, seed 0.
"""

import argparse
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

import ehra  # noqa: E402,F401
from ehra.references import Sine  # noqa: E402
from ehra.sim import simulate  # noqa: E402
from ehra.tune import TuneSettings, tune  # noqa: E402
from rig_family import FAMILY, HELD_OUT, family_rig  # noqa: E402

SETTINGS = TuneSettings(budget=48, popsize=8, seed=0, train_scenarios=2, train_duration=3.0, accept_duration=0.0)
REFERENCE = Sine(amplitude=0.5, frequency=0.5)
DURATION = 3.0


def main(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--rigs", default=",".join(list(FAMILY) + list(HELD_OUT)))
    p.add_argument("--controllers", default="pid,pidff,fpid,ibsoc")
    a = p.parse_args(argv)
    for rig_name in a.rigs.split(","):
        rig = family_rig(rig_name)
        for c in a.controllers.split(","):
            t0 = time.time()
            res = tune(c, rig, SETTINGS, progress=False)
            run = simulate(rig, c, REFERENCE, gains=res.gains, duration=DURATION, store_every=int(DURATION * 1000))
            print(f"{rig_name} {c} {float(run.metrics['rmse_rad']):.6g} {run.status} "
                  f"{res.objective:.6g} {res.default_objective:.6g} {time.time() - t0:.0f}", flush=True)


if __name__ == "__main__":
    main()
