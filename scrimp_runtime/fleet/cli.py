"""Command lines of the Zenoh fleet (extra ``zenoh``): ``scrimp-agent``, ``scrimp-router``, ``scrimp-fleet``.

    scrimp-router --listen tcp/127.0.0.1:7447
    scrimp-agent --fleet demo --id 3 --start 4,10 --connect tcp/127.0.0.1:7447     # waits for a goal and a start
    scrimp-fleet launch --agents 16 --map warehouse --seed 0                        # router + 16 agents, to completion
    scrimp-fleet credentials --fleet demo --agents 16 --out ~/.scrimp/demo          # Zenoh authentication and access control
    scrimp-fleet manage --fleet demo --goals 3:4,12                                 # goals and start for agents run by hand
    scrimp-fleet judge records/agent-*.jsonl                                        # safety from the agents' own records
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading
import time

import numpy as np

from ..console import ArgumentParser
from ..errors import ScrimpError
from .protocol import validate_agent_id, validate_fleet_name
from .scheduling import SCHED_POLICIES, one_runtime_thread, set_scheduling, shared_cores_policy


def _cell(text: str) -> tuple[int, int]:
    try:
        row, col = (int(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected ROW,COL (for example 4,10), got {text!r}") from None
    return row, col


def _goals(text: str) -> dict[int, tuple[int, int]]:
    """``ID:ROW,COL;ID:ROW,COL...`` as ``{id: (row, col)}``."""
    goals: dict[int, tuple[int, int]] = {}
    for item in (part.strip() for part in text.split(";")):
        agent, colon, cell = item.partition(":")
        if not colon or not agent.strip().isdigit():
            raise argparse.ArgumentTypeError(f"expected ID:ROW,COL;ID:ROW,COL... (for example 3:4,12;5:6,1), got {item!r}")
        if int(agent) in goals:
            raise argparse.ArgumentTypeError(f"agent {int(agent)} has two goals in {text!r}")
        goals[int(agent)] = _cell(cell)
    return goals


def _ids(text: str) -> list[int]:
    try:
        ids = [int(v) for v in text.split(",")]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected agent ids ID,ID,... (for example 3,5), got {text!r}") from None
    if len(set(ids)) != len(ids):
        raise argparse.ArgumentTypeError(f"an agent id is named twice in {text!r}")
    return ids


def _zenoh_arguments(parser: argparse.ArgumentParser, mode: str, connect: list[str]) -> None:
    group = parser.add_argument_group("zenoh (passed through)")
    group.add_argument("--mode", choices=("client", "peer", "router"), default=mode, help=f"session mode (default {mode})")
    group.add_argument("--connect", action="append", default=None, metavar="ENDPOINT", help=f"endpoint to connect to (default {connect or 'none'})")
    group.add_argument("--listen", action="append", default=None, metavar="ENDPOINT", help="endpoint to listen on")
    group.add_argument("--zenoh-config", metavar="FILE", help="a Zenoh JSON5 config file (TLS, authentication, access control)")
    group.add_argument("--lease-ms", type=int, default=3000, help="link lease: a frozen peer is dropped after this long (default 3000)")
    parser.set_defaults(_default_connect=connect)


def _options(args):
    from .agent import ZenohOptions

    connect = tuple(args.connect) if args.connect is not None else tuple(args._default_connect)
    return ZenohOptions(mode=args.mode, connect=connect, listen=tuple(args.listen or ()), config_file=args.zenoh_config, lease_ms=args.lease_ms)


def _tie_break_argument(parser: argparse.ArgumentParser, note: str) -> None:
    from ..planning.planner import DEFAULT_TIE_BREAK, SETTLE_MODES

    parser.add_argument("--tie-break", choices=SETTLE_MODES, default=DEFAULT_TIE_BREAK,
                        help=f"how the team's proposals are settled: pibt (the collision shield), value (the paper's), random, stop, lacam (a real-time LaCAM lookahead over the shield's PIBT: backs off in corridors), auto (the lookahead one-shot; Zenoh agents settle it as lacam); "
                             f"{note} (default {DEFAULT_TIE_BREAK})")


# ------------------------------------------------------------------------------------ scrimp-agent
def agent_parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(
        prog="scrimp-agent", description="One robot's SCRIMP agent over Zenoh (see scrimp_runtime.fleet.agent).",
        epilog="Zenoh's runtime runs in one thread (its receive, send and network work handed over to one worker) unless the "
               "environment sets ZENOH_RUNTIME (ZENOH_RUNTIME='()' gives Zenoh's defaults).")
    parser.add_argument("--fleet", default="default", help="fleet name: key expressions live under scrimp/<fleet>/ (default 'default')")
    parser.add_argument("--id", type=int, required=True, help="this agent's id (unique in the fleet)")
    parser.add_argument("--start", type=_cell, required=True, help="the robot's cell ROW,COL")
    parser.add_argument("--goal", type=_cell, help="a goal ROW,COL (default: wait for the manager's)")
    parser.add_argument("--map", default="warehouse", help="built-in map name or .map file (default warehouse)")
    parser.add_argument("--model", help="model package folder (default: the bundled model)")
    parser.add_argument("--seed", type=int, default=0, help="the fleet's seed (all agents of a fleet share it)")
    _tie_break_argument(parser, "all agents of a fleet share it")
    parser.add_argument("--phase-timeout", type=float, default=2.0, help="seconds to wait for the others in each phase (default 2)")
    parser.add_argument("--ask-after", type=float, default=0.02,
                        help="seconds a phase waits before asking the members it misses to publish again (at once when it has their later "
                             "messages; then twice as long each time; 0 = never ask; default 0.02)")
    parser.add_argument("--follow-timeout", type=float, default=2.0, help="seconds to wait for the agent ahead to leave (default 2)")
    parser.add_argument("--start-timeout", type=float, default=120.0, help="seconds to wait for a goal and a start (default 120)")
    parser.add_argument("--isolation-timeout", type=float, default=30.0,
                        help="seconds without a quorum (the states of a strict majority of the fleet's members: the router is down, "
                             "the fleet out of reach) before the agent stops, holding its cell, and exits with status 3; while it "
                             "waits it holds its cell and resumes when the fleet is back (default 30)")
    parser.add_argument("--record", metavar="FILE",
                        help="append the agent's own record to FILE (JSON lines: every start, move and end, each flushed before "
                             "the move is announced), for scrimp-fleet judge")
    parser.add_argument("--max-steps", type=int, help="stop after this many steps")
    parser.add_argument("--step-period", type=float, default=0.0, help="shortest step in seconds (a robot's time to drive a cell)")
    faults = parser.add_argument_group("fault injection (validation runs)")
    faults.add_argument("--drop-outgoing", type=float, default=0.0, metavar="P", help="lose each outgoing message with probability P")
    faults.add_argument("--delay-outgoing", type=float, default=0.0, metavar="P", help="send each outgoing message late with probability P")
    faults.add_argument("--delay-seconds", type=float, default=1.0, help="how late a delayed message may be (default 1 s)")
    parser.add_argument("--paced", action="store_true", help="begin each step only on the manager's tick (fleet-sim --planner zenoh)")
    parser.add_argument("--sched", choices=SCHED_POLICIES, default="normal",
                        help="the process's CPU scheduling policy (Linux): 'batch' (SCHED_BATCH) keeps this agent's threads, when a "
                             "message wakes them, from preempting the other processes of the machine; for agents that share a "
                             "machine's cores, as scrimp-fleet launch runs them (default normal)")
    parser.add_argument("--json", action="store_true", help="print the agent's report as JSON when it stops")
    _zenoh_arguments(parser, "client", ["tcp/127.0.0.1:7447"])
    return parser


def agent_main(argv: list[str] | None = None) -> int:
    args = agent_parser().parse_args(argv)
    try:
        set_scheduling(args.sched)
        from .agent import Agent, AgentConfig

        config = AgentConfig(
            agent_id=args.id, start=args.start, fleet=args.fleet, map=args.map, model=args.model, seed=args.seed, goal=args.goal,
            tie_break=args.tie_break, ask_after=args.ask_after,
            phase_timeout=args.phase_timeout, follow_timeout=args.follow_timeout, start_timeout=args.start_timeout,
            isolation_timeout=args.isolation_timeout, record=args.record,
            max_steps=args.max_steps, step_period=args.step_period, paced=args.paced, zenoh=_options(args),
            drop_probability=args.drop_outgoing, delay_probability=args.delay_outgoing, delay_seconds=args.delay_seconds,
        )
        agent = Agent(config)
        signal.signal(signal.SIGTERM, lambda *_: agent.stop())
        signal.signal(signal.SIGINT, lambda *_: agent.stop())
        one_runtime_thread()  # before the session opens (and only once the agent is set up: nothing else to run here)
        report = agent.run()
    except ScrimpError as error:
        print(f"scrimp-agent: error: {error}", file=sys.stderr)
        return 2
    summary = {
        "agent_id": report.agent_id, "steps": report.steps, "moves": report.moves, "on_goal": report.on_goal, "cell": list(report.cell),
        "held": dict(report.held), "injected": dict(report.injected), "drops": dict(report.drops), "received": report.received,
        "bytes_received": report.bytes_received, "bytes_sent": report.bytes_sent, "asked": report.asked, "resent": report.resent,
        "median_step_ms": round(1000 * float(np.median(report.step_seconds)), 3) if report.step_seconds else None,
        "cpu_ms_per_step": round(1000 * report.cpu_seconds / max(1, report.steps), 3),
        "median_step_cpu_ms": round(1000 * float(np.median(report.step_cpu_seconds)), 3) if report.step_cpu_seconds else None,
        "median_step_thread_cpu_ms": round(1000 * float(np.median(report.step_thread_seconds)), 3) if report.step_thread_seconds else None,
        "p95_step_ms": round(1000 * float(np.percentile(report.step_seconds, 95)), 3) if report.step_seconds else None,
        "failure": report.failure,
    }
    print(json.dumps(summary) if args.json else f"scrimp-agent {report.agent_id}: {summary}", flush=True)
    if report.failure:
        from .agent import EXIT_HALTED

        print(f"scrimp-agent: agent {report.agent_id}: {report.failure}", file=sys.stderr)
        return EXIT_HALTED
    return 0


# ------------------------------------------------------------------------------------ scrimp-router
def router_parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(prog="scrimp-router", description="A Zenoh router for a fleet with no other infrastructure; runs until interrupted.")
    _zenoh_arguments(parser, "router", [])
    parser.set_defaults(listen=None)
    return parser


def router_main(argv: list[str] | None = None) -> int:
    args = router_parser().parse_args(argv)
    if args.listen is None:
        args.listen = ["tcp/127.0.0.1:7447"]
    try:
        import zenoh

        options = _options(args)
        stop = threading.Event()
        signal.signal(signal.SIGTERM, lambda *_: stop.set())
        signal.signal(signal.SIGINT, lambda *_: stop.set())
        with zenoh.open(options.config()) as session:
            print(f"scrimp-router: {session.zid()} listening on {', '.join(options.listen)}", flush=True)
            while not stop.wait(0.5):
                pass
    except (ScrimpError, Exception) as error:  # noqa: BLE001 - zenoh raises its own ZError on a taken port
        from .agent import zenoh_error_text

        print(f"scrimp-router: error: {zenoh_error_text(error)}", file=sys.stderr)
        return 2
    return 0


# ------------------------------------------------------------------------------------ scrimp-fleet
def fleet_parser() -> argparse.ArgumentParser:
    parser = ArgumentParser(prog="scrimp-fleet", description="Run a fleet of Zenoh agents on this machine.")
    commands = parser.add_subparsers(dest="command", required=True)
    launch = commands.add_parser("launch", help="start a router and N agent processes, assign goals, run to completion, stop, report")
    launch.add_argument("--agents", type=int, default=16, help="number of agents (default 16)")
    launch.add_argument("--map", default="warehouse", help="built-in map name or .map file (default warehouse)")
    launch.add_argument("--scen", help="MovingAI .scen file for the starts and goals (default: random, from --seed)")
    launch.add_argument("--seed", type=int, default=0, help="seed of the instance and of the fleet's draws")
    launch.add_argument("--model", help="model package folder (default: the bundled model)")
    _tie_break_argument(launch, "passed to every agent")
    launch.add_argument("--fleet", default="launch", help="fleet name (default 'launch')")
    launch.add_argument("--port", type=int, help="router port on 127.0.0.1 (default: a free one)")
    launch.add_argument("--max-steps", type=int, default=256, help="step limit (default 256)")
    launch.add_argument("--timeout", type=float, default=600.0,
                        help="wall-clock limit of the whole launch in seconds, router and agents included: at the limit the agents are "
                             "told to stop, and those still running a few seconds later are terminated (default 600)")
    launch.add_argument("--step-period", type=float, default=0.0, help="the agents' shortest step in seconds (scrimp-agent --step-period; default 0)")
    launch.add_argument("--json", action="store_true", help="print the result as JSON")
    launch.add_argument("--open", action="store_true", help="run the router without authentication and access control (default: generated credentials)")
    launch.add_argument("--sched", choices=SCHED_POLICIES, default=shared_cores_policy(),
                        help="the agents' CPU scheduling policy (scrimp-agent --sched; default batch on Linux: they share this machine's cores)")
    credentials = commands.add_parser(
        "credentials", help="write a fleet's Zenoh credentials and access-control rules into a folder, for a fleet run by hand",
        description="Generate one user and password per agent, one for the manager and one for the router, and write the Zenoh "
                    "configuration files that let only them into the fleet's key space, each agent publishing only under its own id "
                    "(router.json5, manager.json5, agent-<id>.json5, credentials.txt; readable by their owner only).")
    credentials.add_argument("--fleet", required=True, help="fleet name")
    credentials.add_argument("--agents", type=int, required=True, help="agent ids 0..N-1 get credentials")
    credentials.add_argument("--out", required=True, metavar="FOLDER", help="where to write the files (created, mode 0700)")
    manage = commands.add_parser(
        "manage", help="the fleet manager for agents started by hand: wait for them, send their goals and the start, follow the run, report",
        description="Connect to the fleet's router, wait until the expected agents are alive, send each its goal "
                    "(scrimp/<fleet>/agent/<id>/goal) and the start (scrimp/<fleet>/control), follow their reported states "
                    "until every agent stands on its goal, the step limit, the timeout, or a stop by somebody else; then "
                    "send stop (the agents exit with their reports) and report. Exit status: 0 all on their goals without "
                    "collision, 1 not (step limit, timeout, stopped, collision), 2 an error (bad input, no router, agents "
                    "that did not join), 130 interrupted (a started fleet is told to stop).")
    who = manage.add_mutually_exclusive_group(required=True)
    who.add_argument("--goals", type=_goals, metavar="ID:ROW,COL;...", help="each agent's goal, for example '3:4,12;5:6,1'")
    who.add_argument("--agents", type=int, metavar="N", help="agents 0..N-1, random goals from --seed")
    who.add_argument("--ids", type=_ids, metavar="ID,ID,...", help="these agents, random goals from --seed")
    manage.add_argument("--seed", type=int, default=0,
                        help="seed of the random goals: those of scrimp-fleet launch's instance for this seed, map and number of agents (default 0)")
    manage.add_argument("--fleet", default="default", help="fleet name, as the agents' --fleet (default 'default')")
    manage.add_argument("--map", default="warehouse", help="the agents' map: built-in name or .map file (default warehouse)")
    manage.add_argument("--model", help="the agents' model package folder (default: the bundled model)")
    manage.add_argument("--join-timeout", type=float, default=120.0, help="seconds to wait for the agents to be alive (default 120)")
    manage.add_argument("--max-steps", type=int, default=256, help="step limit (default 256)")
    manage.add_argument("--timeout", type=float, default=600.0, help="wall-clock limit of the run in seconds, from the start (default 600)")
    manage.add_argument("--json", action="store_true", help="print the result as JSON")
    _zenoh_arguments(manage, "client", ["tcp/127.0.0.1:7447"])
    judge = commands.add_parser(
        "judge", help="judge a fleet's safety from its agents' own records (scrimp-agent --record): every step they took",
        description="Read the agents' record files (JSON lines of every start, move and end, each written before the move was "
                    "announced) and count the times two agents held one cell at once, steps the manager never heard included. "
                    "Exit status: 0 none, 1 some, 2 a file that cannot be read.")
    judge.add_argument("records", nargs="+", metavar="FILE", help="the agents' record files")
    judge.add_argument("--json", action="store_true", help="print the judgement as JSON")
    return parser


def _verdict(result) -> str:
    verdict = (f"solved in {result.makespan} steps" if result.solved
               else f"not solved ({result.ended}): {result.on_goal} of {result.agents} on goal after {result.steps} steps")
    if result.stopped_by_another:
        verdict += " (somebody else stopped the fleet)"
    if result.records is not None:
        records = result.records
        safety = (f"collisions {result.collisions} in the steps the manager heard; {records['overlaps']} times two agents held one "
                  f"cell at once in the agents' own records ({records['moves']} moves of {records['agents']} agents)")
    else:
        safety = f"collisions {result.collisions} in the steps the manager heard (scrimp-fleet judge reads the agents' --record files: every step)"
    return f"{verdict}; {safety}; {1000 * result.seconds_per_step:.1f} ms per step, {result.wall_s:.1f} s wall"


def _manage(args) -> int:
    """``scrimp-fleet manage``: ``manager.run_to_goals`` over a session of the fleet's router."""
    from .manager import FleetManager, run_to_goals
    from ..world.grid import load_map
    from ..world.scenario import random_instance_on

    grid = load_map(args.map)
    for name in ("join_timeout", "timeout"):
        if not getattr(args, name) > 0:
            raise ScrimpError(f"--{name.replace('_', '-')} must be > 0 s, got {getattr(args, name):g}")
    if args.max_steps < 1:
        raise ScrimpError(f"--max-steps must be at least 1, got {args.max_steps}")
    log = lambda text: print(f"scrimp-fleet: {text}", file=sys.stderr, flush=True)  # noqa: E731
    if args.goals is not None:
        goals = args.goals
    else:
        ids = sorted(args.ids) if args.ids is not None else list(range(args.agents))
        if not ids:
            raise ScrimpError(f"--agents must be at least 1, got {args.agents}")
        instance = random_instance_on(grid, len(ids), args.seed)
        goals = {a: (int(r), int(c)) for a, (r, c) in zip(ids, instance.goals)}
        log(f"random goals of seed {args.seed}; that instance's starts (scrimp-agent --start): "
            + "; ".join(f"agent {a} at {r},{c}" for a, (r, c) in zip(ids, instance.starts.tolist())))
    validate_fleet_name(args.fleet)
    taken: dict[tuple[int, int], int] = {}
    for agent, cell in goals.items():
        validate_agent_id(agent)
        if not grid.is_free(cell):
            raise ScrimpError(f"agent {agent}: goal {cell} is not a free cell of {grid.name or args.map}")
        if cell in taken:
            raise ScrimpError(f"agents {taken[cell]} and {agent} have the same goal {cell}")
        taken[cell] = agent
    session = _options(args).open()
    try:
        manager = FleetManager(session, args.fleet, grid, args.model)
        try:
            result = run_to_goals(manager, goals, max_steps=args.max_steps, timeout=args.timeout, join_timeout=args.join_timeout, log=log)
        finally:
            manager.close()
    finally:
        session.close()
    if args.json:
        report = {k: v for k, v in result.to_json().items() if k != "agent_reports"}  # the agents print their own
        print(json.dumps({"fleet": args.fleet, "goals": {str(a): list(goals[a]) for a in sorted(goals)}, **report}, indent=2))
    else:
        print(f"scrimp-fleet: {result.agents} agents of fleet {args.fleet!r} on {args.map}: {_verdict(result)}")
    return 0 if result.solved and result.safe else 1


def _judge(args) -> int:
    """``scrimp-fleet judge``: the fleet's safety from its agents' own records."""
    from .records import judge, read_records

    verdict = judge(read_records(args.records))
    if args.json:
        print(json.dumps(verdict, indent=2))
    else:
        print(f"scrimp-fleet: {verdict['agents']} agents, {verdict['moves']} moves: {verdict['overlaps']} times two agents held one cell at once")
        for overlap in verdict["where"]:
            print(f"  cell {tuple(overlap['cell'])}: agents {overlap['agents'][0]} and {overlap['agents'][1]} from {overlap['from']:.3f}"
                  + ("" if overlap["until"] is None else f" until {overlap['until']:.3f}"))
    return 0 if verdict["overlaps"] == 0 else 1


def _write_credentials(args) -> int:
    from .access import FleetCredentials

    if args.agents < 1:
        raise ScrimpError(f"--agents must be at least 1, got {args.agents}")
    files = FleetCredentials.generate(args.fleet, range(args.agents)).write(args.out)
    print(f"scrimp-fleet: credentials of fleet {args.fleet!r} for agents 0..{args.agents - 1} in {files.folder}\n"
          f"  router:  scrimp-router --zenoh-config {files.router}\n"
          f"  agent k: scrimp-agent --fleet {args.fleet} --id k ... --zenoh-config {files.folder}/agent-k.json5\n"
          f"  manager: scrimp-fleet manage --fleet {args.fleet} --goals ID:ROW,COL;... --zenoh-config {files.manager}")
    return 0


def fleet_main(argv: list[str] | None = None) -> int:
    args = fleet_parser().parse_args(argv)
    try:
        if args.command == "credentials":
            return _write_credentials(args)
        if args.command == "manage":
            return _manage(args)
        if args.command == "judge":
            return _judge(args)
        from .manager import launch
        from ..world.grid import load_map
        from ..world.scenario import load_instance, random_instance_on

        if args.agents < 1:
            raise ScrimpError(f"--agents must be at least 1, got {args.agents}")

        if args.scen:
            instance = load_instance(args.scen, args.agents, map_path=args.map if args.map.endswith(".map") else None)
        else:
            instance = random_instance_on(load_map(args.map), args.agents, args.seed)
        map_spec = args.map if not args.scen or args.map.endswith(".map") else args.map
        result = launch(instance.grid, map_spec, instance.starts, instance.goals, fleet=args.fleet, seed=args.seed, model=args.model,
                        max_steps=args.max_steps, timeout=args.timeout, port=args.port, tie_break=args.tie_break,
                        agent_args=["--step-period", repr(args.step_period)] if args.step_period else None,
                        access_control=not args.open, sched=args.sched)
    except ScrimpError as error:
        print(f"scrimp-fleet: error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("scrimp-fleet: interrupted", file=sys.stderr)
        return 130
    if args.json:
        print(json.dumps(result.to_json(), indent=2))
    else:
        print(f"scrimp-fleet: {result.agents} agents on {args.map}, seed {args.seed}: {_verdict(result)}")
    return 0 if result.solved and result.safe else 1


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    commands = {"agent": agent_main, "router": router_main, "fleet": fleet_main}
    if not argv or argv[0] not in commands:
        print("usage: python -m scrimp_runtime.fleet.cli {agent,router,fleet} ...", file=sys.stderr)
        return 2
    return commands[argv[0]](argv[1:])


if __name__ == "__main__":
    time.sleep(0)
    raise SystemExit(main())
