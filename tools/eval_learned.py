"""Both pushing tasks with the learned controller alone (:class:`mgwarp.control.controllers.LearnedController`).

python tools/eval_learned.py --checkpoint runs/local/model.safetensors --iterations 4 --out runs/local/eval

The one-world runner (``mgwarp.control.tasks.run_task``) drives the scene; the controller is the network
iterated with FK feedback (no Jacobian, no IK). Prints one row per task and writes ``summary.json``.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import torch

from mgwarp.cli.common import quiet_warp
from mgwarp.control.controllers import LearnedController, checkpoint_skin
from mgwarp.control.learned import PolicyConfig
from mgwarp.control.tasks import TASKS, make_task, run_task
from mgwarp.robot import Robot


def _f(x: float | None) -> str:
    return "-" if x is None else f"{x:.1f}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--checkpoint", required=True)
    parser.add_argument("--tasks", nargs="+", default=list(TASKS), choices=TASKS)
    parser.add_argument("--iterations", type=int, default=4)
    parser.add_argument("--gain", type=float, default=1.0)
    parser.add_argument("--no-zero", action="store_true", help="no structural zero")
    parser.add_argument("--query-scale", type=float, default=1.0)
    parser.add_argument("--max-step", type=float, default=0.02)
    parser.add_argument("--max-steps", type=int, default=None, help="control steps at most (default: the task's)")
    parser.add_argument("--noise-mm", type=float, default=0.0, help="Gaussian noise on the observed M0 [mm]")
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument("--out", default=None)
    args = parser.parse_args(argv)
    quiet_warp()
    torch.set_num_threads(args.threads)
    robot = Robot.default()
    skin = checkpoint_skin(args.checkpoint, robot)
    config = PolicyConfig(
        iterations=args.iterations,
        gain=args.gain,
        structural_zero=not args.no_zero,
        query_scale=args.query_scale,
        max_step=args.max_step,
    )
    controller = LearnedController(robot, skin, args.checkpoint, policy=config)
    if args.noise_mm > 0:
        gen = torch.Generator(device=controller.torch_device).manual_seed(0)
        inner = controller.command

        def noisy(q, m0, mg):
            noise = torch.randn(m0.shape, generator=gen, device=m0.device, dtype=m0.dtype)
            return inner(q, m0 + 1e-3 * args.noise_mm * noise, mg)

        controller.command = noisy
    rows = []
    for task in args.tasks:
        t0 = time.time()
        spec = make_task(task, robot)
        result = run_task(spec, robot, skin, controller, max_steps=args.max_steps)
        s = result.summary
        s["wall_s"] = time.time() - t0
        s["policy"] = config.to_dict()
        s["checkpoint"] = str(args.checkpoint)
        rows.append(s)
        objs = ", ".join(f"{k} {_f(v)}" for k, v in s["object_final_error_mm"].items())
        print(
            f"{task}: steps {s['steps']} success {s['success']} contact err "
            f"{_f(s['contact_error_median_mm'])} / {_f(s['contact_error_p95_mm'])} / {_f(s['contact_error_max_mm'])} mm"
            f" | {objs} | stray {s['stray_contact_steps']} | table {s['table_depth_max_mm']:.1f} mm / "
            f"{s['table_press_steps']} | failed {s['failed_pushes']} | {s['control_step_ms_median']:.1f} ms/step, "
            f"{s['wall_s']:.0f} s",
            flush=True,
        )
    if args.out:
        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        (out / "summary.json").write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
