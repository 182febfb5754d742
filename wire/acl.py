"""Who may do what on the bus: the role table, and the router's zenoh ``access_control`` from it.

The identity of a service is the common name (CN) of its TLS certificate (:mod:`wire.pki`):

==================  =====================================================================
CN                  role
==================  =====================================================================
``gateway-<dev>``   the device gateway of device ``<dev>``
``assist-<dev>``    the edge assist service of device ``<dev>``
``learner``         the learner (records trials, trains, serves and announces models)
``api``             the clinic's REST service (sessions, trials, e-stop, training)
==================  =====================================================================

Anything else (a certificate of another CN, e.g. ``stranger``) matches no subject and gets the
default permission: deny. A certificate from another CA, or none, cannot even connect (mTLS).

The table (:func:`role_grants`) is written with the key builders of :class:`wire.keys.Keys`, so
the ACL follows the wire contract; it lives here rather than in ``wire/keys.py`` only to keep
that module free of policy. Each grant is a *verb* on a key expression:

=============  ===========================================================================
verb           zenoh messages it allows (flow seen from the subject's side of the router)
=============  ===========================================================================
``publish``    put ingress (send puts)
``subscribe``  declare_subscriber ingress; put egress (receive) — never put ingress
``query``      query ingress; reply egress (receive the answers)
``serve``      declare_queryable ingress; query egress (receive queries); reply ingress
``token``      liveliness_token ingress (declare one's own liveliness token)
``observe``    declare_liveliness_subscriber + liveliness_query ingress; liveliness_token egress
=============  ===========================================================================

Discovery (derived, not written in the table): zenoh clients filter on the writer side — a
publisher sends a put only if it knows of a matching subscriber, and a querier (``declare_querier``)
only if it knows of a matching queryable. So each ``publish`` grant on ``K`` also gets
declare_subscriber *egress* on the key of every ``subscribe`` grant (of any role) that intersects
``K`` (e.g. gateway-hd2-1 must be told of the learner's subscriber on ``{p}/device/*/state``), and
each ``query`` grant gets declare_queryable egress on every intersecting ``serve`` key. Measured
on the real router: without it the gateway's state never reached a learner subscribed with a
wildcard. This reveals to a publisher which keys are subscribed, never any data.

zenoh allows a message if a rule's key expression *includes* the message's key, so a grant on
``{p}/device/*/state`` lets a subscriber on exactly that (or narrower) key through, but not one
on ``{p}/**``; and a wildcard *query* such as ``{p}/device/*/control`` is not delivered to a
gateway whose serve grant is ``{p}/device/hd2-1/control`` (query one device at a time, as the
clinic does). Common names match exactly (no globs), so the router is given the device ids
(``rehab router --acl-devices hd2-1,hd2-2`` or ``--acl-pki DIR``).

:func:`allowed` evaluates the generated ACL the way zenoh does (default, explicit deny over
allow, inclusion), for unit tests and for ``rehab router --acl-explain``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Iterable, Mapping, Sequence

from wire.keys import Keys, validate_id, validate_prefix

__all__ = [
    "ROLES", "VERBS", "Grant", "role_grants", "subjects_for", "router_access_control", "allowed",
    "identity_role", "MESSAGES", "FLOWS", "DISCOVERY", "permissions", "grants_by_subject", "can",
    "device_link_access_control",
]

ROLES = ("gateway", "assist", "learner", "api")
DEVICE_ROLES = ("gateway", "assist")
FLOWS = ("ingress", "egress")
MESSAGES = (
    "put", "delete", "declare_subscriber", "query", "reply", "declare_queryable",
    "liveliness_token", "liveliness_query", "declare_liveliness_subscriber",
)

#: verb -> (message, flow) pairs it allows on its key, flows seen from the subject's side
VERBS: dict[str, tuple[tuple[str, str], ...]] = {
    "publish": (("put", "ingress"),),
    "subscribe": (("declare_subscriber", "ingress"), ("put", "egress")),
    "query": (("query", "ingress"), ("reply", "egress")),
    "serve": (("declare_queryable", "ingress"), ("query", "egress"), ("reply", "ingress")),
    "token": (("liveliness_token", "ingress"),),
    "observe": (("declare_liveliness_subscriber", "ingress"), ("liveliness_query", "ingress"),
                ("liveliness_token", "egress")),
}
#: verb -> (verb of the counterpart whose declarations it must learn, message, flow)
DISCOVERY: dict[str, tuple[str, str, str]] = {
    "publish": ("subscribe", "declare_subscriber", "egress"),
    "query": ("serve", "declare_queryable", "egress"),
}


@dataclass(frozen=True)
class Grant:
    """``verb`` on key expression ``key``, and why the role needs it."""

    verb: str
    key: str
    why: str = ""

    def __post_init__(self) -> None:
        if self.verb not in VERBS:
            raise ValueError(f"verb {self.verb!r} must be one of {tuple(VERBS)}")


def role_grants(role: str, keys: Keys) -> tuple[Grant, ...]:
    """The grants of ``role``; ``keys`` carries the prefix (and, for gateway/assist, the device).

    This is THE role table: every service's declarations (see the services' module docs)
    must be covered here, and nothing else is allowed.
    """
    p = keys.prefix
    if role in DEVICE_ROLES and keys.device_id is None:
        raise ValueError(f"role {role!r} needs Keys with a device_id")
    if role == "gateway":  # gateway/service.py
        return (
            Grant("publish", keys.state, "StateBatch: every 1 kHz sample"),
            Grant("publish", keys.session, "trial_started / trial_ended / phase events"),
            Grant("publish", keys.status, "DeviceStatus counters"),
            Grant("publish", keys.fault, "FaultEvent"),
            Grant("subscribe", keys.command, "ForceCommand from its assist"),
            Grant("serve", keys.control, "start/stop trial, estop, rearm, status"),
            Grant("serve", keys.trials, "device-side TrialRecord of each kept trial"),
            Grant("token", keys.alive("gateway", keys.device_id), "device online"),
        )
    if role == "assist":  # assist/service.py
        return (
            Grant("publish", keys.command, "ForceCommand to its device"),
            Grant("publish", keys.assist_status, "ServiceStatus"),
            Grant("publish", keys.trial_summaries, "TrialSummary of each trial"),
            Grant("subscribe", keys.state, "its device's state stream"),
            Grant("subscribe", keys.session, "its device's trial boundaries"),
            Grant("subscribe", f"{p}/models/*/current", "model announcements"),
            Grant("query", f"{p}/models/*/current", "current model of a task (at start-up)"),
            Grant("query", f"{p}/models/*/versions/*", "model blobs"),
            Grant("query", keys.trials, "join a running trial from its device's record"),
            Grant("serve", keys.trial_summaries, "TrialSummary on request"),
            Grant("token", keys.alive("assist", keys.device_id), "assist online"),
            Grant("observe", keys.alive_any("learner"), "a learner (re)appearing"),
        )
    if role == "learner":  # learner/service.py
        return (
            Grant("subscribe", keys.all_devices("state"), "record every device's trials"),
            Grant("subscribe", keys.all_devices("session"), "trial boundaries of every device"),
            Grant("query", f"{p}/device/*/trial/*", "repair a recording from the device's record"),
            Grant("serve", keys.learner_control, "train / promote / roll back / list (api only)"),
            Grant("serve", f"{p}/models/*/versions/*", "model blobs"),
            Grant("serve", f"{p}/models/*/current", "current model of a task"),
            Grant("publish", f"{p}/models/*/current", "model announcements"),
            Grant("publish", f"{p}/learner/*/status", "learner ServiceStatus"),
            Grant("publish", keys.learner_recordings, "a trial's recording stored / refused"),
            Grant("publish", keys.learner_jobs, "a training job ended"),
            Grant("token", keys.alive_any("learner"), "learner online"),
        )
    if role == "api":  # clinic/zenoh_bus.py
        return (
            Grant("subscribe", keys.all_devices("status"), "device status"),
            Grant("subscribe", keys.all_devices("fault"), "device faults"),
            Grant("subscribe", keys.all_devices("session"), "trial events"),
            Grant("subscribe", keys.all_devices("state"), "telemetry streams"),
            Grant("subscribe", f"{p}/assist/*/status", "assist status"),
            Grant("subscribe", keys.all_trial_summaries, "per-trial summaries"),
            Grant("subscribe", keys.learner_recordings, "recordings stored / refused"),
            Grant("subscribe", keys.learner_jobs, "training jobs ended"),
            Grant("query", keys.all_devices("control"), "start/stop trial, estop, rearm, status"),
            Grant("query", keys.learner_control, "train / promote / roll back / recordings"),
            Grant("query", keys.all_trial_summaries, "a missed per-trial summary"),
            Grant("observe", f"{p}/alive/**", "who is online"),
        )
    raise ValueError(f"role {role!r} must be one of {ROLES}")


def subjects_for(devices: Iterable[str]) -> dict[str, tuple[str, str | None]]:
    """``CN -> (role, device or None)`` for the given devices."""
    out: dict[str, tuple[str, str | None]] = {}
    for dev in devices:
        validate_id(dev, "device id")
        for role in DEVICE_ROLES:
            out[f"{role}-{dev}"] = (role, dev)
    out["learner"] = ("learner", None)
    out["api"] = ("api", None)
    return out


def identity_role(cn: str, devices: Iterable[str]) -> tuple[str, str | None] | None:
    """``(role, device)`` of a certificate CN, or None if it is no one's (denied everything)."""
    return subjects_for(devices).get(cn)


def _rule_id(cn: str, message: str, flow: str) -> str:
    return f"{cn}:{message}:{flow}"


def _intersects(a: str, b: str) -> bool:
    import zenoh

    return zenoh.KeyExpr(a).intersects(zenoh.KeyExpr(b))


def grants_by_subject(prefix: str = "rehab", devices: Sequence[str] = ()) -> dict[str, tuple[Grant, ...]]:
    """``CN -> grants`` of every subject for these devices."""
    return {cn: role_grants(role, Keys(prefix, dev)) for cn, (role, dev) in subjects_for(devices).items()}


def permissions(prefix: str = "rehab", devices: Sequence[str] = ()) -> dict[str, dict[tuple[str, str], list[str]]]:
    """``CN -> {(message, flow): [key_expr, ...]}``: the table expanded, discovery included."""
    table = grants_by_subject(prefix, devices)
    every = [g for grants in table.values() for g in grants]
    out: dict[str, dict[tuple[str, str], list[str]]] = {}
    for cn, grants in table.items():
        perms: dict[tuple[str, str], list[str]] = {}

        def add(message: str, flow: str, key: str) -> None:
            bucket = perms.setdefault((message, flow), [])
            if key not in bucket:
                bucket.append(key)

        for grant in grants:
            for message, flow in VERBS[grant.verb]:
                add(message, flow, grant.key)
        for grant in grants:
            if grant.verb in DISCOVERY:
                other_verb, message, flow = DISCOVERY[grant.verb]
                for other in every:
                    if other.verb == other_verb and _intersects(other.key, grant.key):
                        add(message, flow, other.key)
        out[cn] = perms
    return out


def router_access_control(prefix: str = "rehab", devices: Sequence[str] = ()) -> dict:
    """zenoh's ``access_control`` object for the router: default deny, one subject per CN,
    one allow rule per (CN, message, flow) with the keys the role table grants (discovery
    included), one policy per CN. No deny rules: everything not granted is denied."""
    validate_prefix(prefix)
    devices = list(dict.fromkeys(devices))
    rules, subjects, policies = [], [], []
    for cn, perms in permissions(prefix, devices).items():
        rule_ids = []
        for (message, flow), key_exprs in sorted(perms.items()):
            rule_id = _rule_id(cn, message, flow)
            rules.append({"id": rule_id, "permission": "allow", "flows": [flow],
                          "messages": [message], "key_exprs": list(key_exprs)})  # fmt: skip
            rule_ids.append(rule_id)
        subjects.append({"id": cn, "cert_common_names": [cn]})
        policies.append({"id": cn, "rules": rule_ids, "subjects": [cn]})
    return {"enabled": True, "default_permission": "deny", "rules": rules, "subjects": subjects,
            "policies": policies}  # fmt: skip


def device_link_access_control(prefix: str, device_id: str) -> dict:
    """zenoh's ``access_control`` of a gateway that listens for its own assist (the direct
    gateway↔assist link, :func:`wire.network.gateway_link_settings`).

    zenoh applies access control to every remote transport of a session, whatever its mode, so
    the gateway enforces this on its listener as the router does on its own (verified on
    zenoh-python 1.10: ``tests/integration/test_device_link.py``). Default deny; two subjects:

    * ``assist-<device>`` may only do what the state/command loop needs, the same grants the
      router gives it on those two keys: subscribe to the state (declare_subscriber ingress, put
      egress), publish commands (put ingress) and learn the gateway's command subscriber
      (declare_subscriber egress: clients filter on the writer's side). Nothing else passes
      the link either way: the gateway never relays it to the rest of the bus.
    * ``router`` (the clinic's router, already enforcing every client's grants): everything, as
      when the gateway was only its client.

    Any other certificate of the clinic CA matches no subject (deny); another CA's, or none,
    cannot complete the mTLS handshake.
    """
    validate_prefix(prefix)
    validate_id(device_id, "device id")
    keys = Keys(prefix, device_id)
    assist, rules = f"assist-{device_id}", []
    for message, flow, key in (("declare_subscriber", "ingress", keys.state), ("put", "egress", keys.state),
                               ("put", "ingress", keys.command),
                               ("declare_subscriber", "egress", keys.command)):  # fmt: skip
        rules.append({"id": _rule_id(assist, message, flow), "permission": "allow", "flows": [flow],
                      "messages": [message], "key_exprs": [key]})  # fmt: skip
    router_rule = {"id": "router:all", "permission": "allow", "flows": list(FLOWS), "messages": list(MESSAGES),
                   "key_exprs": [f"{prefix}/**"]}  # fmt: skip
    return {"enabled": True, "default_permission": "deny", "rules": [*rules, router_rule],
            "subjects": [{"id": assist, "cert_common_names": [assist]},
                         {"id": "router", "cert_common_names": ["router"]}],
            "policies": [{"id": assist, "rules": [r["id"] for r in rules], "subjects": [assist]},
                         {"id": "router", "rules": ["router:all"], "subjects": ["router"]}]}  # fmt: skip


def _includes(rule_key: str, key: str) -> bool:
    """Does key expression ``rule_key`` include ``key`` (zenoh's semantics)?"""
    import zenoh

    return zenoh.KeyExpr(rule_key).includes(zenoh.KeyExpr(key))


def allowed(acl: Mapping, cn: str | None, message: str, flow: str, key: str) -> bool:
    """Would zenoh's router allow ``message`` on ``key`` in ``flow`` for a subject of CN ``cn``?

    Mirrors zenoh's decision: a subject matching no configured subject gets the default; an
    explicit deny including the key beats an allow; otherwise an allow including it, else the
    default.
    """
    if message not in MESSAGES or flow not in FLOWS:
        raise ValueError(f"unknown message/flow {message!r}/{flow!r}")
    default = acl.get("default_permission", "deny") == "allow"
    if not acl.get("enabled", False):
        return True
    subject_ids = {s["id"] for s in acl.get("subjects", ()) if cn in s.get("cert_common_names", ())}
    if not subject_ids:
        return default
    rules = {r["id"]: r for r in acl.get("rules", ())}
    matching = []
    for policy in acl.get("policies", ()):
        if subject_ids & set(policy.get("subjects", ())):
            for rule_id in policy.get("rules", ()):
                rule = rules[rule_id]
                if message in rule["messages"] and flow in rule["flows"] and any(
                        _includes(k, key) for k in rule["key_exprs"]):  # fmt: skip
                    matching.append(rule["permission"])
    if "deny" in matching:
        return False
    if default:
        return True
    return "allow" in matching


def can(acl: Mapping, cn: str | None, verb: str, key: str) -> bool:
    """True if every (message, flow) of ``verb`` on ``key`` is allowed for ``cn``."""
    return all(allowed(acl, cn, m, f, key) for m, f in VERBS[verb])
