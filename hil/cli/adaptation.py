"""``hil adaptation``: the online estimates a controller keeps across restarts
(``[adaptation] state_file``): show them, or reset them so that the next start
learns from the configuration's values again (a new EPS, camera or tyres)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path


def add_subparser(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("adaptation", help="show or reset the online estimates kept across restarts")
    what = p.add_subparsers(dest="adaptation_command", metavar="ACTION", required=True)
    show = what.add_parser("show", help="the estimates kept, and whether the next start will use them")
    show.add_argument("state_file", type=Path, metavar="FILE")
    show.add_argument("--config", type=Path, metavar="CONFIG", help="the configuration the next start uses")
    show.add_argument("--json", action="store_true", help="the file's JSON as it is")
    show.set_defaults(func=run_show)
    reset = what.add_parser("reset", help="forget them: the next start begins from the configuration")
    reset.add_argument("state_file", type=Path, metavar="FILE")
    reset.set_defaults(func=run_reset)


def run_show(args: argparse.Namespace) -> int:
    from hil.config.settings import ControllerConfig, load_config
    from hil.control.adaptation import Adaptation
    from hil.errors import UserError
    from hil.runtime.adaptation_store import load

    state, why = load(args.state_file)
    if state is None:
        raise UserError(f"{args.state_file}: no estimates to show ({why})")
    if args.json:
        print(json.dumps(state, indent=2, sort_keys=True))
        return 0
    config = load_config(args.config) if args.config is not None else ControllerConfig()
    est = config.estimator
    dt = config.timing.period_ms / 1e3
    probe = Adaptation(config.adaptation, config.vehicle, dt, est.camera_latency_steps, est.actuator_latency_steps)
    refused = probe.restore(state)
    ms = 1e3 * dt
    for name, key, confident in (
        ("camera latency", "camera_latency_steps", "camera_confident"),
        ("actuator latency", "actuator_latency_steps", "actuator_confident"),
    ):
        value = state.get(key)
        shown = f"{value} periods = {value * ms:.0f} ms" if isinstance(value, int) else repr(value)
        print(f"{name:<18} {shown}  ({'confident' if state.get(confident) else 'not confident'})")
    yaw_confident = "confident" if state.get("yaw_confident") else "not confident"
    print(f"{'yaw gain':<18} {state.get('yaw_gain')!r}  ({yaw_confident})")
    offset = state.get("steer_offset_rad")
    learnt = {"straight": "  (learnt on a straight)", "yaw": "  (learnt from the yaw response)"}
    source = state.get("steer_offset_from")
    source = learnt.get(source, "") if isinstance(source, str) else ""  # a malformed file shows no origin
    print(f"{'steering offset':<18} {offset!r} rad" if not isinstance(offset, float) else
          f"{'steering offset':<18} {offset:+.5f} rad{source}")  # fmt: skip
    configured = config.vehicle.understeer_gradient_rad_per_mps2
    if "understeer_rad_per_mps2" not in state:
        print(f"{'understeer':<18} not kept (the configured vehicle's, {configured:+.5f} rad s^2/m)")
    elif refused:
        print(f"{'understeer':<18} {state['understeer_rad_per_mps2']!r}")
    else:  # as the next start takes it: within the bounds
        model = f"{probe.understeer:+.5f} rad s^2/m in the model"
        print(f"{'understeer':<18} {model} (configured vehicle: {configured:+.5f})")
    if refused:
        print(f"the next start will not use them: {refused}")
    else:
        print("the next start begins from these latencies (within the uncertainty set's bounds)")
    return 0


def run_reset(args: argparse.Namespace) -> int:
    from hil.errors import UserError

    path = args.state_file
    if not path.exists():
        print(f"{path}: nothing kept")
        return 0
    if not path.is_file():
        raise UserError(f"{path}: not a file")
    try:
        path.unlink()
    except OSError as err:
        raise UserError(f"{path}: cannot remove it: {err.strerror or err}") from None
    print(f"{path}: removed; the next start begins from the configuration's latencies")
    return 0
