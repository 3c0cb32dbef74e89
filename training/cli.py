"""scrimp-train: PPO + imitation learning of SCRIMPNet (the loop: training/train.py).

    scrimp-train --preset compact --run-dir runs/compact --set total_steps=200000
    scrimp-train --preset compact --run-dir runs/compact --set max_minutes=20    # stops with a checkpoint (so does Ctrl-C)
    scrimp-train --run-dir runs/compact --resume                                   # goes on with the run's own settings
    scrimp-train --config my.toml --resume
    scrimp-train plot runs/compact
    scrimp-train weights runs/compact/checkpoint.pt weights.pt     # weights only, to fine-tune from
    scrimp-train --set init_weights=weights.pt ...
    scrimp-train relabel --store ~/scrimp-demos ...     # demonstrations where the policy falls behind the expert
    scrimp-train campaign --run-dir ~/runs/ddg ...      # rounds of relabel, behaviour cloning and selection, resumable
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import shlex
import sys
from pathlib import Path

from scrimp_runtime.console import ArgumentParser
from scrimp_runtime.errors import ScrimpError

from .checkpoints import save_weights
from .config import TrainConfig, make_config
from .evaluation import EVAL_DENSITIES
from .network import PRESETS
from .plots import plot
from .train import train


def summary(result: dict, config: TrainConfig, resume_command: str) -> str:
    """What a finished session did, why it stopped, where its files are and how to go on."""
    state, evaluation = result["state"], result["last_eval"]
    redo = "nothing to redo" if result["cut"] == "between iterations" else "redone on resume"
    if result["stopped"] == "max_minutes":
        reason = f"max_minutes={config.max_minutes:g} reached ({result['cut']}; {redo})"
    elif result["stopped"] == "interrupted":
        reason = f"interrupted (Ctrl-C; {result['cut']}; {redo})"
    elif result["stopped"] == "iterations":
        reason = f"--iterations {result['iterations_done']} done"
    else:
        reason = f"total_steps={config.total_steps:,} reached"
    if evaluation is None:
        evaluated = "none yet" if config.eval_every else "none (eval_every=0)"
    else:
        when = "the untrained network" if evaluation["iteration"] < 0 else f"after iteration {evaluation['iteration']}, {evaluation['world_steps']:,} world steps"
        cases = "/".join(f"{evaluation[f'eval_sr_{int(100 * d)}']:.0f}" for d in EVAL_DENSITIES)
        densities = "/".join(f"{int(100 * d)}" for d in EVAL_DENSITIES)
        on_goal = "" if evaluation.get("eval_isr") is None else f", agents on goal {evaluation['eval_isr']:.2f}"
        evaluated = f"success {evaluation['eval_sr']:.1f}% ({cases}% at {densities}% obstacles){on_goal}; {when}"
    run_dir, checkpoint = Path(config.run_dir), result["checkpoint"]
    go_on = resume_command if result["stopped"] != "total_steps" else f"{resume_command} --set total_steps=N (N > {state['world_steps']:,})"
    return "\n".join([
        f"scrimp-train stopped: {reason}",
        f"  world steps      {state['world_steps']:,}",
        f"  iterations       {state['iteration']} ({result['iterations_done']} this session)",
        f"  wall time        {result['session_seconds']:.1f} s this session (the run's iterations so far: {state['wall_seconds']:.1f} s)",
        f"  last evaluation  {evaluated}",
        f"  checkpoint       {checkpoint} (weights only: scrimp-train weights {checkpoint} OUT.pt)",
        f"  run folder       {run_dir} (log.jsonl, config.json; curves: scrimp-train plot {run_dir})",
        f"  resume           {go_on}",
    ])


def build_parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(prog="scrimp-train", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--config", help="TOML file with TrainConfig keys")
    parser.add_argument("--preset", choices=sorted(PRESETS), help="network preset (default compact)")
    parser.add_argument("--run-dir", help="run folder (checkpoints, log.jsonl, curves.png)")
    parser.add_argument("--seed", type=int, help="seed of the whole run")
    parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="override a config key (repeatable)")
    parser.add_argument("--resume", action="store_true", help=(
        "continue from RUN_DIR/checkpoint.pt with the settings the run was started with (RUN_DIR/config.json); what this "
        "command line gives (--preset, --config, --seed, --set) wins over them and is kept for the sessions after. max_minutes "
        "bounds each session, the resumed one too"))
    parser.add_argument("--iterations", type=int, help="stop after this many iterations (total_steps still bounds)")
    parser.add_argument("--no-progress", action="store_true", help="no progress bar")
    parser.add_argument("--json", action="store_true", help="print the final state as JSON")
    parser.add_argument("--list-keys", action="store_true", help="print every config key with its default and help")
    parser.add_argument("--ray", nargs="?", const="local", metavar="ADDRESS", help=(
        "collect the rollout's rollout_workers shares (and the expert's plans) on Ray actors, one per share, of `threads` CPUs "
        "each; the learner stays in this process. Without ADDRESS a local Ray instance; else auto, HOST:PORT or ray://HOST:PORT "
        "(every node needs the project installed: scripts/setup.sh all,ray). Same result as without --ray for the same split"))
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["weights"]:
        weights_parser = ArgumentParser(prog="scrimp-train weights", description="write a checkpoint's weights (no optimizer) to a small file")
        weights_parser.add_argument("checkpoint")
        weights_parser.add_argument("out")
        args = weights_parser.parse_args(argv[1:])
        try:
            print(save_weights(args.checkpoint, args.out))
        except (ScrimpError, OSError) as error:
            print(f"scrimp-train: error: {error}", file=sys.stderr)
            return 2
        return 0
    if argv[:1] == ["campaign"]:
        from .campaign import main as campaign_main

        return campaign_main(argv[1:])
    if argv[:1] == ["relabel"]:
        from .relabel import main as relabel_main

        return relabel_main(argv[1:])
    if argv[:1] == ["plot"]:
        plot_parser = ArgumentParser(prog="scrimp-train plot", description="draw a run's training curves to RUN_DIR/curves.png")
        plot_parser.add_argument("run_dir")
        plot_parser.add_argument("--out", help="PNG path (default RUN_DIR/curves.png)")
        args = plot_parser.parse_args(argv[1:])
        try:
            print(plot(args.run_dir, args.out))
        except ScrimpError as error:
            print(f"scrimp-train: error: {error}", file=sys.stderr)
            return 2
        return 0
    args = build_parser().parse_args(argv)
    if args.list_keys:
        for item in dataclasses.fields(TrainConfig):
            print(f"{item.name} = {item.default!r}  # {item.metadata.get('help', '')}")
        return 0
    resume_command = shlex.join(["scrimp-train", *(a for a in argv if a != "--resume"), "--resume"])
    config = None
    try:
        extra = {k: v for k, v in (("run_dir", args.run_dir), ("seed", args.seed)) if v is not None}
        config = make_config(args.preset, args.config, args.set, resume=args.resume, **extra)
        result = train(config, resume=args.resume, progress=not args.no_progress, max_iterations=args.iterations, ray_address=args.ray)
    except ScrimpError as error:
        print(f"scrimp-train: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # before training began, or again while the stop was written: the last checkpoint stands
        checkpoint = Path(config.run_dir) / "checkpoint.pt" if config is not None else None
        where = f"checkpoint at {checkpoint}; resume with {resume_command}" if checkpoint is not None and checkpoint.exists() else "no checkpoint written"
        print(f"\nscrimp-train: stopped (Ctrl-C); {where}", file=sys.stderr)
        return 130
    print(summary(result, config, resume_command), file=sys.stderr if args.json else sys.stdout)  # stdout stays one JSON document
    if args.json:
        print(json.dumps({"state": result["state"], "last": result["last"], "stopped": result["stopped"]}, default=str))
    return 130 if result["stopped"] == "interrupted" else 0


if __name__ == "__main__":
    raise SystemExit(main())
