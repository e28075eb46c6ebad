"""Access control of a distributed session, deny by default: what each host may send, from the manifest.

The base host's router enforces Zenoh's ``access_control`` with these rules
(docs/distributed.md lists them). A host is known by its TLS certificate's
common name, its host name (``irmap certs init`` writes it), so the rules hold
only for links that are TLS with mutual authentication. What a host may *send*
(put, reply, declare a subscriber, a queryable or a liveliness token, query) is
restricted to its role's keys and its own nodes' names; what reaches it is not
(the router delivers to a host what it subscribed to, and it could subscribe only
to its role's keys). The base host, which runs the router, the grid, the logger
and the CLI's swaps and map queries, may send anything.
"""

from __future__ import annotations

from typing import Any

from irmap.framework.messages import ROOT

#: every message kind Zenoh 1.x access control knows
ALL_MESSAGES = ["put", "delete", "declare_subscriber", "query", "declare_queryable", "reply", "liveliness_token",
                "declare_liveliness_subscriber", "liveliness_query"]


#: the verbatim chunks irmap's keys use: ``**`` never matches one (Zenoh 1.x), so "everything" lists them
VERBATIM = ("@host", "@node", "@status", "@replay")


def every_key(session: str) -> list[str]:
    """Every key of a session: ``irmap/<session>/**`` and each verbatim-chunk subtree."""
    return [f"{ROOT}/{session}/**", *(f"{ROOT}/{session}/{v}/**" for v in VERBATIM)]


def _keys(session: str, *parts: str) -> list[str]:
    return [f"{ROOT}/{session}/{p}" for p in parts]


def host_rules(session: str, role: str, nodes: list[str]) -> dict[str, list[str]]:
    """message kind -> the key expressions a host of ``role`` running ``nodes`` may send it on."""
    own = lambda *templates: [t.format(n=n) for t in templates for n in nodes]  # noqa: E731
    rules = {
        # every node: its status and progress, its liveliness token, watching the others', learning where
        # they are after a restart; every host's launcher the same, and asking what the base host speaks
        "put": _keys(session, *own("@status/{n}", "*/progress/{n}")),
        "liveliness_token": _keys(session, *own("@node/{n}")),
        "declare_liveliness_subscriber": _keys(session, "@node/*"),
        "liveliness_query": _keys(session, "@node/*"),
        "declare_subscriber": _keys(session, "*/progress/*"),
        "query": _keys(session, "@host/*", "*/description", "@replay/**"),
        "declare_queryable": [],
        "reply": [],
    }
    if role == "robot":  # the simulator or the robot's driver: its scans, run state and description
        rules["put"] += _keys(session, "*/scan", "*/run")
        served = _keys(session, "*/run", "*/description", "@replay/*/scan")
        rules["declare_queryable"] += served
        rules["reply"] += served
    elif role == "edge":  # the learners: the scans in, their own patches out, their swaps
        rules["declare_subscriber"] += _keys(session, "*/scan")
        rules["put"] += _keys(session, *own("*/ism/{n}"))
        served = _keys(session, *own("@replay/*/ism/{n}", "*/swap/{n}/prepare", "*/swap/{n}/commit"))
        rules["declare_queryable"] += served
        rules["reply"] += served
    return {k: v for k, v in rules.items() if v}


def access_control(session: str, hosts: dict[str, str], nodes_of: dict[str, list[str]]) -> dict[str, Any]:
    """Zenoh's ``access_control`` block: ``hosts`` maps a host name to its role, ``nodes_of`` to its nodes."""
    rules: list[dict[str, Any]] = [
        {"id": "deliver", "permission": "allow", "flows": ["egress"], "messages": ALL_MESSAGES,
         "key_exprs": every_key(session)}]
    subjects, policies = [], []
    for host, role in hosts.items():
        ids = []
        if role == "base":
            rules.append({"id": f"{host}-all", "permission": "allow", "flows": ["ingress"], "messages": ALL_MESSAGES,
                          "key_exprs": every_key(session)})
            ids.append(f"{host}-all")
        else:
            for message, keys in host_rules(session, role, nodes_of.get(host, [])).items():
                rid = f"{host}-{message}"
                rules.append({"id": rid, "permission": "allow", "flows": ["ingress"], "messages": [message],
                              "key_exprs": keys})
                ids.append(rid)
        subjects.append({"id": host, "cert_common_names": [host]})
        policies.append({"id": host, "rules": ["deliver", *ids], "subjects": [host]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}
