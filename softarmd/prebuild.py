"""Build (or load) every compiled library the daemon, the plant and the tests use.

Run before starting the loop on a new machine, or on a host before the slow emulated guest
of the vcan suite, so that nothing is compiled where it costs most:
    python -m softarmd.prebuild
"""

from __future__ import annotations

import sys
import time


def main() -> int:
    from sim_bus.plant import ArmPlant, true_params
    from softarmd.control import Controller
    from softarmd.daemon import cycle_step, fast_cycle
    from softarmd.estimate.estimator import ConfigurationEstimator
    from softarmd.model import ArmModel, ArmParams, native

    t0 = time.monotonic()
    nominal = ArmParams.paper()
    built = [
        ArmModel(nominal).library, ArmModel(nominal, coords="uv").library,
        ArmModel(nominal, mass_at="tip").library,
        Controller(nominal).library, Controller(nominal, payload_columns=True).library,
        ArmPlant(true_params(0.0)).library, ArmPlant(nominal).library,
        ConfigurationEstimator(nominal.n).library,
    ]
    for lib in built:
        print(f"  {lib.path.name}: {'compiled' if lib.compiled else 'interpreted'}")
    helpers = {"inplace_call": native._call_helper(), "cycle_step": cycle_step._compiled(),
               "fast_cycle": fast_cycle._library()}
    for name, fn in helpers.items():
        print(f"  {name}: {'compiled' if fn is not None else 'Python (no C compiler)'}")
    print(f"prebuild: {len(built) + len(helpers)} libraries ready in "
          f"{time.monotonic() - t0:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
