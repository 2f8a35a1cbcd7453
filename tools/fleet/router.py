"""``rt fleet router``: Zenoh's own router, with the access control a fleet needs (issue 16).

The router is Zenoh's (eclipse-zenoh in router mode: the engine ``zenohd`` runs);
``--print-config`` writes the same configuration as JSON for ``zenohd -c``.  Routers chain:
a depot router ``--connect``\\ s to a cloud one.

With ``--users FILE`` (Zenoh's user/password dictionary, one ``user:password`` per line)
every session must authenticate, and access control (default **deny**) applies:

* a **vehicle** (every user not named below; its user name is its vehicle ID) may publish,
  delete, declare its liveliness token and answer queries only under ``<prefix>/<its ID>/**``;
* a **reader** (``--readers``: engineers' sessions, ``rt fleet watch``/``record``, ``rt diag``)
  may subscribe, query and watch liveliness under ``<prefix>/**``, and publish nothing;
* a **relay** (``--relays``: a downstream router forwarding its vehicles) may publish under
  ``<prefix>/**``;
* an **uplink** (``--uplinks``: the Zenoh IDs of upstream routers, fixed there with ``--id``)
  may subscribe here and so carry the data up the chain.  It is named by its ID because on
  a link it opened the upstream router is not authenticated here (Zenoh authenticates the
  side that connects: the depot, as a relay, at the cloud);
* the router delivers (egress) everything under ``<prefix>/**`` to whoever may receive it.
"""
from __future__ import annotations

import json
import re
from pathlib import Path

__all__ = ["acl_config", "read_users", "router_config"]

_PUBLISH = ["put", "delete", "liveliness_token", "declare_queryable", "reply"]
_READ = ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"]
_ID = re.compile(r"^[A-Za-z0-9_.-]+$")


def read_users(path: str | Path) -> list[str]:
    """The user names of a Zenoh usrpwd dictionary file; ValueError naming the line if malformed."""
    names = []
    for n, line in enumerate(Path(path).read_text().splitlines(), 1):
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        user, sep, pw = s.partition(":")
        if not sep or not user or not pw:
            raise ValueError(f"{path}:{n}: expected user:password")
        if not _ID.match(user):
            raise ValueError(f"{path}:{n}: user {user!r}: letters, digits, '_', '.', '-' only (it is a key segment)")
        if user in names:
            raise ValueError(f"{path}:{n}: user {user!r} twice")
        names.append(user)
    if not names:
        raise ValueError(f"{path}: no users")
    return names


_ZID = re.compile(r"^[0-9a-f]{1,32}$")


def check_zid(z: str) -> str:
    if not _ZID.match(z):
        raise ValueError(f"Zenoh ID {z!r}: 1 to 32 lower-case hex digits")
    return z


def acl_config(users: list[str], readers: list[str], relays: list[str], prefix: str = "rt",
               uplinks: list[str] = ()) -> dict:
    for who, group in (("--readers", readers), ("--relays", relays)):
        missing = sorted(set(group) - set(users))
        if missing:
            raise ValueError(f"{who}: {', '.join(missing)} not in the users file")
    vehicles = [u for u in users if u not in readers and u not in relays]
    rules = [{"id": f"publish-{v}", "permission": "allow", "flows": ["ingress"], "messages": _PUBLISH,
              "key_exprs": [f"{prefix}/{v}/**"]} for v in vehicles]
    rules += [{"id": "read", "permission": "allow", "flows": ["ingress"], "messages": _READ,
               "key_exprs": [f"{prefix}/**"]},
              {"id": "relay", "permission": "allow", "flows": ["ingress"], "messages": _PUBLISH + _READ,
               "key_exprs": [f"{prefix}/**"]},
              {"id": "deliver", "permission": "allow", "flows": ["egress"], "messages": _PUBLISH + _READ,
               "key_exprs": [f"{prefix}/**"]}]
    subjects = [{"id": u, "usernames": [u]} for u in users]
    policies = ([{"rules": [f"publish-{v}", "deliver"], "subjects": [v]} for v in vehicles]
                + [{"rules": ["read", "deliver"], "subjects": [r]} for r in readers]
                + [{"rules": ["relay", "deliver"], "subjects": [r]} for r in relays])
    if uplinks:
        subjects.append({"id": "uplinks", "zids": [check_zid(z) for z in uplinks]})
        policies.append({"rules": ["read", "deliver"], "subjects": ["uplinks"]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}


def router_config(listen: list[str], connect: list[str], users_file: str | None = None,
                  readers: list[str] = (), relays: list[str] = (), prefix: str = "rt",
                  user: str = "", password: str = "", zid: str = "", uplinks: list[str] = ()) -> dict:
    """The router's Zenoh configuration (what ``zenohd -c`` takes as JSON)."""
    cfg: dict = {"mode": "router", "listen": {"endpoints": list(listen)},
                 "connect": {"endpoints": list(connect)}, "scouting": {"multicast": {"enabled": False}}}
    if zid:
        cfg["id"] = check_zid(zid)
    auth: dict = {}
    if uplinks and not users_file:
        raise ValueError("--uplinks name who may read through access control: give --users FILE")
    if users_file:
        users = read_users(users_file)
        auth["dictionary_file"] = str(Path(users_file).resolve())
        cfg["access_control"] = acl_config(users, list(readers), list(relays), prefix, list(uplinks))
    if user:                                  # this router's own credentials, upstream
        auth["user"], auth["password"] = user, password
    if auth:
        cfg["transport"] = {"auth": {"usrpwd": auth}}
    return cfg


def open_router(cfg: dict):
    import zenoh

    c = zenoh.Config()
    for key, value in _flatten(cfg):
        c.insert_json5(key, json.dumps(value))
    return zenoh.open(c)


def _flatten(d: dict, base: str = ""):
    for k, v in d.items():
        path = f"{base}/{k}" if base else k
        if isinstance(v, dict) and k not in ("access_control",):
            yield from _flatten(v, path)
        else:
            yield path, v
