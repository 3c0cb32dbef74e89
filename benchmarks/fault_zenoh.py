"""A Zenoh fleet whose router dies: killed mid-run and restarted, or killed for good (JSON on stdout).

16 agent processes (``--agents``) and a router on this machine run the warehouse instance of ``--seed``
(as ``scrimp-fleet launch`` runs them, with access control). At step ``--kill-at`` the router gets
SIGKILL; with ``--restart-after S`` a new router is started on the same endpoint S seconds later,
without it the router stays dead. Reported, and judged from the agents' own records (every move they
made, the steps the manager never heard included):

- ``overlaps``: the times two agents held one cell at once (the safety claim; 0 is the only good value);
- ``manager_collisions``: what the manager alone saw, for comparison;
- restarted: whether the fleet then solved its instance, its makespan, and how long the agents held
  without a quorum (``held_s``: per agent, from its "no quorum" to its "quorum again" line);
- for good: the agents' exit statuses and how long after the kill the last one had exited (``--isolation-timeout``).

The reference measured in the same run is the same fleet on the same instance with no fault.

    python benchmarks/fault_zenoh.py --json                      # killed at step 10, back 3 s later
    python benchmarks/fault_zenoh.py --json --restart-after -1   # killed for good
"""

from __future__ import annotations

import argparse
import json
import re
import signal
import subprocess
import time
from collections import Counter

from scrimp_runtime import GridMap
from scrimp_runtime.fleet.manager import LocalFleet, collisions, router_command
from scrimp_runtime.world.scenario import random_instance_on


def run(grid, instance, seed: int, kill_at: int | None, restart_after: float, isolation_timeout: float, max_steps: int) -> dict:
    agents = instance.num_agents
    args = ["--isolation-timeout", str(isolation_timeout)]
    with LocalFleet(f"fault{seed}", "warehouse", grid, instance.starts, seed=seed, agent_args=args) as local:
        for agent in range(agents):
            local.spawn(agent)
        local.manager.wait_for(set(range(agents)), timeout=120)
        goals = {k: tuple(int(v) for v in instance.goals[k]) for k in range(agents)}
        local.manager.assign(goals)
        time.sleep(0.5)
        local.manager.start()
        began = time.monotonic()
        killed = None
        if kill_at is not None:
            while (max(local.manager.states) if local.manager.states else -1) < kill_at:
                time.sleep(0.01)
            local.router.send_signal(signal.SIGKILL)
            local.router.wait()
            killed = time.monotonic()
            if restart_after >= 0:
                time.sleep(restart_after)
                local.router = subprocess.Popen(router_command(local.endpoint, local.files and local.files.router),
                                                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        if kill_at is None or restart_after >= 0:
            done = local.manager.wait_until_on_goal(set(range(agents)), max_steps, timeout=300)
            local.manager.stop()
            exits = local.collect(30)
        else:
            done = None
            exits = local.collect(isolation_timeout + 30)
        stopped = round(time.monotonic() - killed, 2) if killed and restart_after < 0 else None  # when the last agent had exited
        trajectory = local.manager.trajectory(list(range(agents)), instance.starts)
        verdict = local.judge_records()
    held = []
    for status, _, err in exits.values():
        for match in re.finditer(r"quorum again at step \d+ \(\d+ members heard\) after ([\d.]+) s", err.decode()):
            held.append(float(match.group(1)))
    return {
        "solved": done is not None,
        "makespan": done,
        "wall_s": round(time.monotonic() - began, 2),
        "overlaps": verdict["overlaps"],
        "moves_judged": verdict["moves"],
        "manager_collisions": collisions(trajectory[: (done or len(trajectory) - 1) + 1]),
        "exit_statuses": {str(k): v for k, v in sorted(Counter(status for status, _, _ in exits.values()).items())},
        "held_s": {"max": max(held), "median": sorted(held)[len(held) // 2]} if held else None,
        "agents_that_held": len(held),
        "all_exited_after_kill_s": stopped,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--agents", type=int, default=16)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--kill-at", type=int, default=10, help="the step at which the router is killed (default 10)")
    parser.add_argument("--restart-after", type=float, default=3.0, help="seconds until a new router starts; < 0: never (default 3)")
    parser.add_argument("--isolation-timeout", type=float, default=10.0, help="the agents' --isolation-timeout (default 10)")
    parser.add_argument("--max-steps", type=int, default=256)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    grid = GridMap.builtin("warehouse")
    instance = random_instance_on(grid, args.agents, args.seed)
    reference = run(grid, instance, args.seed, None, 0.0, args.isolation_timeout, args.max_steps)
    faulty = run(grid, instance, args.seed, args.kill_at, args.restart_after, args.isolation_timeout, args.max_steps)
    out = {"agents": args.agents, "seed": args.seed, "kill_at": args.kill_at, "restart_after": args.restart_after,
           "isolation_timeout": args.isolation_timeout, "reference": reference, "router_killed": faulty}
    print(json.dumps(out, indent=2) if args.json else out)


if __name__ == "__main__":
    main()
