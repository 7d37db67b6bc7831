"""The paper's Fig. 3 (left): a rod under a terminal follower load perpendicular to its centre line.

As the load grows the rod turns a quarter, then into a U, then an S (paper Sec. 3.4.1).
A follower load has no potential, so each equilibrium is found by Newton's method on
the residual with continuation in the load (`hairfield.rod.statics.solve_follower`), and
checked against the closed-form elastica: the tip turns exactly 90 degrees at
P L^2 / EI = K(1/2)^2 and 180 degrees at 4 K(1/2)^2.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import md_table, output_dir  # noqa: E402

from hairfield.rod.elastica import follower_half_turn_load, follower_quarter_turn_load  # noqa: E402
from hairfield.rod.material import at_humidity  # noqa: E402
from hairfield.rod.statics import solve_follower  # noqa: E402
from hairfield.rod.system import make_system  # noqa: E402


def _tip_turn(nodes: np.ndarray) -> float:
    t = nodes[-1] - nodes[-2]
    t /= np.linalg.norm(t)
    # signed turn in the x-z plane from the root tangent +z
    return float(np.degrees(np.unwrap([0.0, np.arctan2(t[0], t[2])])[-1]))


def run(resolution: str = "coarse") -> dict:
    n = {"coarse": 30, "medium": 60, "full": 120}[resolution]
    L = 0.1
    m = at_humidity(0.65)
    EI = float(m.stiffness[0])
    s = make_system(segments=[n], segment_length=[L / n], root_position=np.zeros((1, 3)), root_frame=np.eye(3)[None],
                    stiffness=m.stiffness[None], linear_mass=[0.0], gravity=[0, 0, 0])
    p90, p180 = follower_quarter_turn_load(L, EI), follower_half_turn_load(L, EI)
    # up to 3.2 x the half-turn load: quarter turn, U, S
    targets = {"quarter turn": p90, "U (half turn)": p180, "S": 3.2 * p180}
    loads = np.unique(np.concatenate([np.linspace(0, p90, 6)[1:], np.linspace(p90, p180, 8)[1:],
                                      np.linspace(p180, 3.2 * p180, 30)[1:]]))
    t = time.perf_counter()
    r = solve_follower(s, [1.0, 0.0, 0.0], loads)
    dt = time.perf_counter() - t
    turns = np.array([_tip_turn(x) for x in r.nodes])
    picks = {k: int(np.argmin(np.abs(loads - v))) for k, v in targets.items()}
    return {"segments": n, "EI": EI, "length": L, "loads": loads, "turns": turns, "picks": picks,
            "nodes": r.nodes, "success": r.success, "newton_iterations": r.nit, "seconds": dt,
            "turn_at_p90": float(turns[picks["quarter turn"]]), "turn_at_p180": float(turns[picks["U (half turn)"]])}


def main() -> int:
    r = run("medium")
    d = output_dir("fig3_follower")
    L, EI = r["length"], r["EI"]
    rows = [[k, r["loads"][i] * L**2 / EI, r["turns"][i]] for k, i in r["picks"].items()]
    rep = ["# Follower tip load: quarter turn, U, S (paper Fig. 3 left)", "",
           f"{r['segments']} segments, L = {L} m, EI = {EI:.3g} N m^2; Newton with continuation, "
           f"{r['newton_iterations']} Newton iterations in {r['seconds']:.2f} s, "
           f"all steps converged: {r['success']}.", "",
           md_table(["shape", "P L^2 / EI", "tip turn (deg)"], rows), "",
           f"Closed form: 90 deg at K(1/2)^2 = {follower_quarter_turn_load(1, 1):.4f}, "
           f"180 deg at 4 K(1/2)^2 = {follower_half_turn_load(1, 1):.4f}. Measured: {r['turn_at_p90']:.3f} and "
           f"{r['turn_at_p180']:.3f} deg.", "", "![shapes](fig3_follower.png)"]
    (d / "report.md").write_text("\n".join(rep) + "\n")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(1, 2, figsize=(9, 4), constrained_layout=True)
    for k, i in r["picks"].items():
        x = r["nodes"][i]
        ax[0].plot(x[:, 0] * 100, x[:, 2] * 100, label=f"{k}: PL²/EI = {r['loads'][i] * L**2 / EI:.2f}")
    ax[0].plot([0], [0], "ks")
    ax[0].set_aspect("equal")
    ax[0].set_xlabel("x (cm)")
    ax[0].set_ylabel("z (cm)")
    ax[0].legend(fontsize=7)
    ax[1].plot(r["loads"] * L**2 / EI, r["turns"], ".-")
    for v, lab in [(follower_quarter_turn_load(1, 1), "90"), (follower_half_turn_load(1, 1), "180")]:
        ax[1].axvline(v, color="k", ls=":")
        ax[1].axhline(float(lab), color="k", ls=":")
    ax[1].set_xlabel("P L² / EI")
    ax[1].set_ylabel("tip turn (deg)")
    fig.savefig(d / "fig3_follower.png", dpi=110)
    print("\n".join(rep))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
