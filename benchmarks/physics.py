"""The physics figures the README quotes, measured: model agreement, tracking, observer error.

    python benchmarks/physics.py
"""

from __future__ import annotations

import numpy as np


def main() -> None:
    from stages.sim import checks
    from stages.tasks import get_task

    M_mj, M_pin, g_mj, g_pin = checks.model_agreement(get_task("shaft_in_hole").payload, 20)
    dM, dg = np.abs(M_mj - M_pin).max(), np.abs(g_mj - g_pin).max()
    print(f"Pinocchio vs MuJoCo (with the shaft payload), 20 random q: "
          f"max |dM| {dM:.1e} kg m^2, max |dg| {dg:.1e} N m")

    err = checks.sine_tracking(4.0)
    print(f"tracking a 0.3 rad 0.5 Hz sine on all joints for 4 s: max error {err * 1e3:.3f} mrad")

    press = checks.press_on_the_table()
    print(f"press on the table: MuJoCo contact force {np.linalg.norm(press.force(press.truth)):.1f}"
          f" N, observer {np.linalg.norm(press.force(press.tau_ext)):.1f} N; joint-torque error "
          f"{press.rel_error * 100:.2f}%")


if __name__ == "__main__":
    main()
