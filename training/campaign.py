"""``scrimp-train campaign``: imitation where the policy fails, in rounds that survive interruptions.

Each round of a campaign (folder ``--run-dir``, outside the repository):

1. export: the current weights (the last round's checkpoint; round 0: ``--init-weights``) become an ONNX
   model package, ``models/round-R``, which deployment would load;
2. relabel: that model plays fresh instances of every family with the deployed settling (or the one
   ``--relabel-tie-break`` names), and the windows where it falls furthest behind the expert go into the
   demonstration store (``training.relabel``);
3. train: behaviour cloning on sequences of the store (``scrimp-train`` with ``imitation_ratio=1`` and
   ``demo_replay=1``; the recurrent state and messages carried as the trainer does, Adam's state kept in
   the checkpoint), ``--iterations`` a round;
4. select: the new weights, exported, play the selection set (instances of every family, by default 32
   agents on 32x32 maps, from seeds that neither training nor the evaluation sets draw) with the shield alone and with the default settling;
   the round's score is the success rate summed over both, ties broken by the lower sum of costs. The
   best round's weights, if they beat the initial weights' score (``baseline`` in ``campaign.json``),
   are kept as ``best.pt`` (weights only) and ``models/best``: a checkpoint is chosen by the selection
   set, never by the training loss.

``campaign.json`` records every finished phase, so a campaign stopped anywhere (``--max-minutes``,
Ctrl-C, a lost machine) continues with the phase it was in: ``scrimp-train campaign --run-dir DIR``
again, with the same settings (kept in ``campaign.json``; the command line may change ``--max-minutes``
and ``--rounds`` only). Relabelling is idempotent (the store names files by their content), training
resumes from its checkpoint, selection is recomputed.

    scrimp-train campaign --run-dir ~/runs/ddg --store ~/scrimp-demos-ddg \\
        --init-weights training/weights/compact-paper-754k.pt --max-minutes 120
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import sys
import time
from pathlib import Path

import numpy as np

from scrimp_runtime.console import ArgumentParser
from scrimp_runtime.errors import ScrimpError
from scrimp_runtime.planning.planner import SETTLE_MODES, Planner
from scrimp_runtime.world.keyed_random import keyed_hash

from .checkpoints import save_weights
from .config import make_config
from .demonstrations import DEMO_FAMILIES, DemonstrationStore
from .expert import ExpertConfig
from .relabel import family_instance, relabel

BUNDLED_WEIGHTS = Path(__file__).resolve().parent / "weights" / "compact-paper-754k.pt"
SELECTION_KEY = 0x5E1EC7  # selection instances: seeds keyed by it, below 2**32 (training draws seeds with bit 62 set)


def selection_instances(families: list[str], side: int, agents: int, count: int) -> list[tuple[str, object]]:
    """The selection set: ``count`` instances of each family, from seeds no training or evaluation set uses."""
    out = []
    for family in families:
        for index in range(count):
            seed = int(keyed_hash(SELECTION_KEY, DEMO_FAMILIES.index(family), index)[0] & np.uint64(0x7FFFFFFF)) | 0x80000000
            out.append((family, family_instance(family, side, agents, seed)))
    return out


def select(model, instances: list[tuple[str, object]], max_steps: int = 256) -> dict:
    """Success rate (%) per family and settling, the score (their sum) and the mean sum of costs."""
    rows: dict = {}
    for tie_break in ("pibt", "auto"):
        for family, instance in instances:
            result = Planner(instance.grid, model, seed=0, tie_break=tie_break).solve(instance.starts, instance.goals, max_steps)
            row = rows.setdefault(f"{family} {tie_break}", {"solved": 0, "episodes": 0, "sum_of_costs": []})
            row["episodes"] += 1
            row["solved"] += int(result.metrics.solved)
            row["sum_of_costs"].append(float(result.metrics.sum_of_costs))
    table = {key: {"sr": 100.0 * row["solved"] / row["episodes"], "soc": float(np.mean(row["sum_of_costs"]))} for key, row in rows.items()}
    return {"rows": table, "score": sum(r["sr"] for r in table.values()), "soc": float(np.mean([r["soc"] for r in table.values()]))}


def better(a: dict, b: dict) -> bool:
    """Selection: a higher summed success rate, then a lower sum of costs."""
    return (a["score"], -a["soc"]) > (b["score"], -b["soc"])


def export(weights: Path, out: Path) -> Path:
    from exporter.export import export_package, load_network

    net, training = load_network(weights)
    export_package(net, out, training)
    return out


def run_campaign(run_dir: Path, settings: dict, rounds: int, max_minutes: float, log=print) -> dict:
    """Go on with the campaign in ``run_dir`` until ``rounds`` rounds are done or ``max_minutes`` are spent."""
    from scrimp_runtime import load_model

    import torch

    from .train import train

    began = time.perf_counter()
    deadline = began + 60.0 * max_minutes if max_minutes else math.inf
    run_dir.mkdir(parents=True, exist_ok=True)
    state_path = run_dir / "campaign.json"
    state = json.loads(state_path.read_text()) if state_path.exists() else {"settings": settings, "round": 0, "phase": "export", "rounds": []}
    if state["settings"] != settings:
        changed = sorted(k for k in settings if state["settings"].get(k) != settings[k])
        log(f"campaign {run_dir}: going on with its own settings (campaign.json); ignored from the command line: {', '.join(changed)}")
    settings = state["settings"]

    def save() -> None:
        partial = state_path.with_name(f".{state_path.name}.tmp")
        partial.write_text(json.dumps(state, indent=2))
        os.replace(partial, state_path)

    save()
    families = settings["families"]
    store = DemonstrationStore(settings["store"])
    checkpoint = run_dir / "train" / "checkpoint.pt"
    selection = selection_instances(families, settings["selection_side"], settings["selection_agents"], settings["selection_instances"])
    expert = ExpertConfig(time_limit=settings["expert_time_limit"], max_steps=256, lacam_time_limit=5.0)
    if "baseline" not in state:  # the round-0 weights on the selection set: a round is kept only if it beats them
        export(Path(settings["init_weights"]), run_dir / "models" / "init")
        state["baseline"] = select(load_model(run_dir / "models" / "init"), selection)
        save()
        log(f"baseline (the initial weights): selection score {state['baseline']['score']:.1f} (sum of costs {state['baseline']['soc']:.1f})")
    while state["round"] < rounds and time.perf_counter() < deadline:
        r = state["round"]
        model_dir = run_dir / "models" / f"round-{r}"
        record = state["rounds"][r] if len(state["rounds"]) > r else {"round": r}
        if len(state["rounds"]) <= r:
            state["rounds"].append(record)
        if state["phase"] == "export":
            source = checkpoint if checkpoint.exists() else Path(settings["init_weights"])
            export(source, model_dir)
            state["phase"] = "relabel"
            save()
            log(f"round {r}: exported {source} to {model_dir}")
        if state["phase"] == "relabel":
            started = time.perf_counter()
            record["relabel"] = relabel(load_model(model_dir), store, families, settings["side"], settings["agents"], settings["relabel_instances"],
                                        int(keyed_hash(settings["seed"], 0xDD6, r)[0] >> np.uint64(2)), settings["window"], tie_break=settings["relabel_tie_break"],
                                        fresh=settings["fresh"], expert=expert)
            record["relabel_seconds"] = time.perf_counter() - started
            state["phase"] = "train"
            save()
            log(f"round {r}: relabelled {json.dumps(record['relabel'])}")
        if state["phase"] == "train":
            left = (deadline - time.perf_counter()) / 60.0
            if left <= 0.5:
                break
            overrides = ["imitation_ratio=1", "demo_replay=1", f"demo_store={settings['store']}", f"num_agents={settings['agents']}",
                         f"num_worlds={settings['num_worlds']}", f"learning_rate={settings['learning_rate']}", "eval_every=0", "threads=1",
                         "checkpoint_every=1", "rollout_steps=64", "epochs=1", f"demo_relabelled={settings['mix_relabelled']}",
                         f"demo_families={settings['mix_families']}"]
            if not checkpoint.exists():
                overrides.append(f"init_weights={settings['init_weights']}")
            if max_minutes:
                overrides.append(f"max_minutes={left:.3f}")
            config = make_config("compact", None, overrides, run_dir=str(run_dir / "train"), seed=settings["seed"])
            target = (r + 1) * settings["iterations"]
            have = int(torch.load(checkpoint, map_location="cpu", weights_only=False)["state"]["iteration"]) if checkpoint.exists() else 0
            result = train(config, resume=checkpoint.exists(), progress=False, max_iterations=max(0, target - have))
            record["train"] = {"iteration": result["state"]["iteration"], "imitation": (result["last"] or {}).get("imitation")}
            if result["state"]["iteration"] < target:
                save()
                break  # out of time inside the round's training: resumed there
            state["phase"] = "select"
            save()
            log(f"round {r}: trained to iteration {result['state']['iteration']} (imitation loss {record['train']['imitation']})")
        if state["phase"] == "select":
            export(checkpoint, model_dir.with_name(f"round-{r}-trained"))
            record["selection"] = select(load_model(model_dir.with_name(f"round-{r}-trained")), selection)
            best = state.get("best")
            if better(record["selection"], best["selection"] if best else state["baseline"]):
                save_weights(checkpoint, run_dir / "best.pt")
                if (run_dir / "models" / "best").exists():
                    shutil.rmtree(run_dir / "models" / "best")
                shutil.copytree(model_dir.with_name(f"round-{r}-trained"), run_dir / "models" / "best")
                state["best"] = {"round": r, "selection": record["selection"]}
            state["round"], state["phase"] = r + 1, "export"
            save()
            log(f"round {r}: selection score {record['selection']['score']:.1f} (sum of costs {record['selection']['soc']:.1f}); "
                f"best: {'round ' + str(state['best']['round']) if state.get('best') else 'the initial weights'}")
    return state


def build_parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(prog="scrimp-train campaign", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run-dir", required=True, help="the campaign's folder (outside the repository)")
    parser.add_argument("--store", help="demonstration store folder (default RUN_DIR/demos)")
    parser.add_argument("--init-weights", default=str(BUNDLED_WEIGHTS), help="weights of round 0 (default: the bundled model's)")
    parser.add_argument("--families", default="maze,warehouse,rooms,random", help=f"comma-separated, of {', '.join(DEMO_FAMILIES)}")
    parser.add_argument("--side", type=int, default=24, help="map side of the relabelled and the selection instances")
    parser.add_argument("--agents", type=int, default=16, help="agents per instance (and per training world)")
    parser.add_argument("--relabel-instances", type=int, default=4, help="instances per family relabelled each round")
    parser.add_argument("--window", type=int, default=16, help="steps between the expert's checkpoints")
    parser.add_argument("--selection-instances", type=int, default=8, help="selection instances per family")
    parser.add_argument("--selection-side", type=int, default=32, help="map side of the selection instances")
    parser.add_argument("--selection-agents", type=int, default=32, help="agents per selection instance")
    parser.add_argument("--iterations", type=int, default=20, help="behaviour-cloning iterations per round")
    parser.add_argument("--num-worlds", type=int, default=4, help="demonstrations per imitation iteration")
    parser.add_argument("--learning-rate", type=float, default=1e-4, help="Adam's step size")
    parser.add_argument("--expert-time-limit", type=float, default=1.0, help="seconds of CBS/ECBS per expert plan (then PIBT, then LaCAM)")
    parser.add_argument("--relabel-tie-break", default="auto", choices=SETTLE_MODES, help=(
        "the settling the model plays the relabelled instances with (default: the deployed one; pibt: the shield alone, where the "
        "policy decides the most)"))
    parser.add_argument("--fresh", type=float, default=0.25, help="share of relabelled instances whose expert plan from the starts is stored too")
    parser.add_argument("--mix-relabelled", type=float, default=-1.0, help="share of relabelled windows among replayed demonstrations (< 0: as stored)")
    parser.add_argument("--mix-families", default="", help="relative weights of the families among replayed demonstrations, e.g. maze=2,random=1")
    parser.add_argument("--seed", type=int, default=0, help="keys the relabelled instances and the training")
    parser.add_argument("--rounds", type=int, default=1000, help="stop after this many rounds in all")
    parser.add_argument("--max-minutes", type=float, default=0.0, help="stop this session after this long (0 = no limit); resume by running again")
    return parser


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    run_dir = Path(args.run_dir).expanduser()
    settings = {"families": [f for f in args.families.split(",") if f], "side": args.side, "agents": args.agents,
                "relabel_instances": args.relabel_instances, "window": args.window, "selection_instances": args.selection_instances,
                "selection_side": args.selection_side, "selection_agents": args.selection_agents,
                "iterations": args.iterations, "seed": args.seed, "init_weights": str(Path(args.init_weights).expanduser().resolve()),
                "store": str(Path(args.store).expanduser().resolve()) if args.store else str(run_dir.resolve() / "demos"),
                "learning_rate": args.learning_rate, "num_worlds": args.num_worlds, "expert_time_limit": args.expert_time_limit,
                "mix_relabelled": args.mix_relabelled, "mix_families": args.mix_families, "fresh": args.fresh,
                "relabel_tie_break": args.relabel_tie_break}
    try:
        unknown = [f for f in settings["families"] if f not in DEMO_FAMILIES]
        if unknown or not settings["families"]:
            raise ScrimpError(f"--families must be some of {', '.join(DEMO_FAMILIES)}, got {args.families!r}")
        if min(args.side, args.agents, args.relabel_instances, args.window, args.selection_instances, args.selection_side, args.selection_agents,
               args.iterations, args.num_worlds) < 1:
            raise ScrimpError("--side, --agents, --relabel-instances, --window, --selection-instances, --selection-side, --selection-agents, "
                              "--iterations and --num-worlds must be >= 1")
        if not (run_dir / "campaign.json").exists() and not Path(settings["init_weights"]).is_file():
            raise ScrimpError(f"--init-weights {args.init_weights}: no such file")
        state = run_campaign(run_dir, settings, args.rounds, args.max_minutes, log=lambda line: print(line, flush=True))
    except ScrimpError as error:
        print(f"scrimp-train campaign: error: {error}", file=sys.stderr)
        return 2
    best = state.get("best")
    print(f"campaign {run_dir}: {state['round']} rounds done, in phase {state['phase']}; "
          + (f"best round {best['round']} (score {best['selection']['score']:.1f} against the initial weights' {state['baseline']['score']:.1f}), "
             f"weights {run_dir / 'best.pt'}" if best else "no round beat the initial weights yet"))
    return 0
