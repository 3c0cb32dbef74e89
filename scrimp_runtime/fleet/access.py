"""Who may speak in a fleet's key space: Zenoh's user/password authentication and access control.

Without this, anyone who reaches the router can publish under ``scrimp/<fleet>/``: the agents drop what
is malformed, stale or from a non-member, but a forged stop or goal in the right format still counts.
``FleetCredentials`` generates one user and password per agent, one for the manager and one for the
router, and writes the Zenoh configuration files that enforce them:

- the router authenticates every session against a dictionary of these users (a session without
  valid credentials is refused at the handshake) and applies access-control rules with the default
  ``deny``;
- agent ``k`` may publish only its own state, proposal and commit (``scrimp/<fleet>/agent/<k>/state``,
  ``.../proposal``, ``.../commit``) and its own requests for lost messages (``scrimp/<fleet>/request/*/<k>``), hold only its own liveliness token (``scrimp/<fleet>/alive/<k>/*``)
  and ask only for its own goal (a query on ``scrimp/<fleet>/agent/<k>/goal``);
- the manager may publish goals (``scrimp/<fleet>/agent/*/goal``) and the control key, and answer goal
  queries;
- every member may subscribe to the fleet's keys and receive them; nothing else reaches a session.

So a member cannot speak for another member, and a session that is not a member, or not
authenticated, reaches no agent. ``scrimp-fleet launch`` (and ``fleet-sim --planner zenoh``) set this
up by themselves with fresh credentials in a private temporary folder; ``scrimp-fleet credentials``
writes the same files for a fleet run by hand (router, agents and manager in separate terminals or on
separate machines). The files hold passwords in the clear: they are written readable by their owner
only (mode 0600, folder 0700); copy each agent's file to its robot only.
"""

from __future__ import annotations

import json
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

from ..errors import ScrimpError
from .protocol import keys, validate_agent_id, validate_fleet_name

AGENT_LEAVES = ("state", "proposal", "commit")  # what an agent publishes under its own key


@dataclass(frozen=True)
class FleetCredentials:
    """Users and passwords of one fleet: the router's, the manager's and one per agent id."""

    fleet: str
    router: tuple[str, str]
    manager: tuple[str, str]
    agents: dict[int, tuple[str, str]]

    @classmethod
    def generate(cls, fleet: str, agent_ids) -> FleetCredentials:
        """Fresh random passwords (``secrets``, 128 bits each) for ``agent_ids`` of ``fleet``."""
        validate_fleet_name(fleet)
        ids = sorted({validate_agent_id(a) for a in agent_ids})
        if not ids:
            raise ScrimpError("FleetCredentials needs at least one agent id")

        def user(name: str) -> tuple[str, str]:
            return f"scrimp-{fleet}-{name}", secrets.token_hex(16)

        return cls(fleet, user("router"), user("manager"), {a: user(f"agent-{a}") for a in ids})

    def dictionary(self) -> str:
        """The router's ``dictionary_file``: one ``user:password`` line per authorised session."""
        return "".join(f"{u}:{p}\n" for u, p in (self.router, self.manager, *self.agents.values()))

    def access_control(self) -> dict:
        """The router's ``access_control`` section (Zenoh 1.x): default deny, the rules of the module docstring."""
        k = keys(self.fleet)
        base, agent = k["agent"].rsplit("/", 1)[0], k["agent"]
        rules = [
            {"id": "members-listen", "permission": "allow", "flows": ["ingress", "egress"],
             "messages": ["declare_subscriber", "declare_liveliness_subscriber", "liveliness_query"], "key_exprs": [f"{base}/**"]},
            {"id": "members-receive", "permission": "allow", "flows": ["egress"],
             "messages": ["put", "liveliness_token", "reply"], "key_exprs": [f"{base}/**"]},
            {"id": "manager-speak", "permission": "allow", "flows": ["ingress"],
             "messages": ["put", "declare_queryable", "reply"], "key_exprs": [k["control"], f"{agent}/*/goal"]},
            {"id": "manager-answer", "permission": "allow", "flows": ["egress"], "messages": ["query"], "key_exprs": [f"{agent}/*/goal"]},
        ]
        subjects = [{"id": "members", "usernames": [self.manager[0], *(u for u, _ in self.agents.values())]},
                    {"id": "manager", "usernames": [self.manager[0]]}]
        policies = [{"rules": ["members-listen", "members-receive"], "subjects": ["members"]},
                    {"rules": ["manager-speak", "manager-answer"], "subjects": ["manager"]}]
        for a, (username, _) in self.agents.items():
            rules += [
                {"id": f"agent-{a}-publish", "permission": "allow", "flows": ["ingress"], "messages": ["put"],
                 "key_exprs": [*(f"{agent}/{a}/{leaf}" for leaf in AGENT_LEAVES), f"{k['request']}/*/{a}"]},
                {"id": f"agent-{a}-token", "permission": "allow", "flows": ["ingress"], "messages": ["liveliness_token"],
                 "key_exprs": [f"{k['alive']}/{a}/*"]},
                {"id": f"agent-{a}-ask", "permission": "allow", "flows": ["ingress"], "messages": ["query"], "key_exprs": [f"{agent}/{a}/goal"]},
            ]
            subjects.append({"id": f"agent-{a}", "usernames": [username]})
            policies.append({"rules": [f"agent-{a}-publish", f"agent-{a}-token", f"agent-{a}-ask"], "subjects": [f"agent-{a}"]})
        return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects, "policies": policies}

    def write(self, folder: str | os.PathLike) -> FleetFiles:
        """Write the router's, the manager's and each agent's Zenoh configuration into ``folder`` (owner-only)."""
        folder = Path(folder).expanduser()
        try:
            folder.mkdir(parents=True, exist_ok=True)
            folder.chmod(0o700)
        except OSError as error:
            raise ScrimpError(f"cannot write credentials into {str(folder)!r}: {error}") from None
        files = FleetFiles(folder, folder / "router.json5", folder / "manager.json5",
                           {a: folder / f"agent-{a}.json5" for a in self.agents}, folder / "credentials.txt")
        _private(files.dictionary, self.dictionary())
        router = {"transport": {"auth": {"usrpwd": {"user": self.router[0], "password": self.router[1],
                                                    "dictionary_file": str(files.dictionary.resolve())}}},
                  "access_control": self.access_control(), "scouting": {"multicast": {"enabled": False}}}
        _private(files.router, json.dumps(router, indent=2))
        _private(files.manager, json.dumps(_client(*self.manager), indent=2))
        for a, path in files.agents.items():
            _private(path, json.dumps(_client(*self.agents[a]), indent=2))
        return files


@dataclass(frozen=True)
class FleetFiles:
    """Where ``FleetCredentials.write`` put each Zenoh configuration (pass them as ``--zenoh-config``)."""

    folder: Path
    router: Path
    manager: Path
    agents: dict[int, Path]
    dictionary: Path

    def agent(self, agent_id: int) -> Path:
        if agent_id not in self.agents:
            raise ScrimpError(f"agent id {agent_id} has no credentials in this fleet (ids {_ranges(sorted(self.agents))})")
        return self.agents[agent_id]


def _client(user: str, password: str) -> dict:
    return {"transport": {"auth": {"usrpwd": {"user": user, "password": password}}}, "scouting": {"multicast": {"enabled": False}}}


def _private(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` readable and writable by its owner only, from the first byte on."""
    try:
        descriptor = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        with os.fdopen(descriptor, "w") as out:
            out.write(text)
        path.chmod(0o600)
    except OSError as error:
        raise ScrimpError(f"cannot write {str(path)!r}: {error}") from None


def _ranges(ids: list[int]) -> str:
    return f"{ids[0]}..{ids[-1]}" if ids == list(range(ids[0], ids[-1] + 1)) else ", ".join(map(str, ids))
