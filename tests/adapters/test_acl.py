"""The role table and the router's access_control generated from it (wire.acl).

Decisions are evaluated with ``wire.acl.allowed``, which applies zenoh's rules (default
permission for unknown subjects, explicit deny over allow, the rule's key must include the
message's key). tests/integration/test_secure_bus.py checks the same policy on the real router.
"""

from __future__ import annotations

import itertools

import pytest
import zenoh

from wire import acl as A
from wire.keys import Keys
from wire.network import NetworkSettings

DEVICES = ["hd2-1", "hd2-2"]
ACL = A.router_access_control("rehab", DEVICES)
KNOWN = ["gateway-hd2-1", "gateway-hd2-2", "assist-hd2-1", "assist-hd2-2", "learner", "api"]
EVERYONE = KNOWN + ["stranger", "router", "gateway-hd2-3", "assist-*", "", None]


def who(verb: str, key: str, acl=ACL) -> set[str]:
    """The CNs (of EVERYONE) that may do ``verb`` on ``key``."""
    return {cn for cn in EVERYONE if A.can(acl, cn, verb, key)}


def who_msg(message: str, flow: str, key: str) -> set[str]:
    return {cn for cn in EVERYONE if A.allowed(ACL, cn, message, flow, key)}


# -- shape ----------------------------------------------------------------------------------
def test_structure_is_zenohs_access_control():
    assert ACL["enabled"] is True and ACL["default_permission"] == "deny"
    rule_ids = [r["id"] for r in ACL["rules"]]
    assert len(rule_ids) == len(set(rule_ids))
    for rule in ACL["rules"]:
        assert rule["permission"] == "allow"  # nothing but allows: everything else is denied
        assert len(rule["flows"]) == 1 and rule["flows"][0] in A.FLOWS
        assert len(rule["messages"]) == 1 and rule["messages"][0] in A.MESSAGES
        assert rule["key_exprs"] and all(zenoh.KeyExpr(k) for k in rule["key_exprs"])
        assert len(rule["key_exprs"]) == len(set(rule["key_exprs"]))
    assert {s["id"] for s in ACL["subjects"]} == set(KNOWN)
    for subject in ACL["subjects"]:
        assert subject["cert_common_names"] == [subject["id"]]  # exact CN, one per subject
        assert set(subject) == {"id", "cert_common_names"}  # never zids: not authenticated
    rules = set(rule_ids)
    for policy in ACL["policies"]:
        assert policy["subjects"] == [policy["id"]] and set(policy["rules"]) <= rules
        assert all(r.startswith(policy["id"] + ":") for r in policy["rules"])
    assert {p["id"] for p in ACL["policies"]} == set(KNOWN)


def test_zenoh_accepts_it_in_a_router_config():
    settings = NetworkSettings(mode="router", connect=(), listen=("tcp/127.0.0.1:0",))
    cfg = settings.to_zenoh_config({"access_control": ACL})
    assert '"default_permission":"deny"' in cfg.get_json("access_control")


def test_prefix_and_devices_are_honoured():
    other = A.router_access_control("clinic1/rehab", ["bed-7"])
    assert {s["id"] for s in other["subjects"]} == {"gateway-bed-7", "assist-bed-7", "learner", "api"}
    for rule in other["rules"]:
        assert all(k.startswith("clinic1/rehab/") for k in rule["key_exprs"])
    assert A.can(other, "assist-bed-7", "publish", "clinic1/rehab/device/bed-7/command")
    assert not A.can(other, "assist-bed-7", "publish", "rehab/device/bed-7/command")
    with pytest.raises(ValueError):
        A.router_access_control("rehab", ["bad/id"])
    with pytest.raises(ValueError):
        A.router_access_control("rehab", ["*"])


def test_no_devices_grants_only_learner_and_api():
    bare = A.router_access_control("rehab", [])
    assert {s["id"] for s in bare["subjects"]} == {"learner", "api"}
    assert not A.can(bare, "gateway-hd2-1", "publish", "rehab/device/hd2-1/state")


# -- the policy requirements of issue 11 -----------------------------------------------------
@pytest.mark.parametrize("dev", DEVICES)
def test_only_the_devices_assist_puts_its_command(dev):
    key = f"rehab/device/{dev}/command"
    assert who("publish", key) == {f"assist-{dev}"}
    assert who("subscribe", key) == {f"gateway-{dev}"}
    assert who_msg("delete", "ingress", key) == set()


@pytest.mark.parametrize("dev", DEVICES)
def test_only_the_api_queries_device_control(dev):
    key = f"rehab/device/{dev}/control"
    assert who("query", key) == {"api"}
    assert who_msg("query", "ingress", key) == {"api"}
    assert who("serve", key) == {f"gateway-{dev}"}
    assert who_msg("reply", "ingress", key) == {f"gateway-{dev}"}


def test_only_the_api_queries_learner_control():
    assert who("query", "rehab/learner/control") == {"api"}
    assert who("serve", "rehab/learner/control") == {"learner"}


def test_only_the_learner_tells_its_events_and_only_the_api_hears_them():
    """RecordingEvent on learner/recordings and JobEvent on learner/jobs: the learner puts them,
    the api subscribes (and the learner is told of the api's subscriber: discovery)."""
    for key in ("rehab/learner/recordings", "rehab/learner/jobs"):
        assert who("publish", key) == {"learner"}
        assert who("subscribe", key) == {"api"}
        assert who_msg("put", "ingress", key) == {"learner"}
        assert who_msg("put", "egress", key) == {"api"}
        assert A.allowed(ACL, "learner", "declare_subscriber", "egress", key)


def test_only_the_learner_announces_and_serves_models():
    for task in ("door", "cake"):
        assert who("publish", f"rehab/models/{task}/current") == {"learner"}
        assert who("serve", f"rehab/models/{task}/current") == {"learner"}
        assert who_msg("reply", "ingress", f"rehab/models/{task}/current") == {"learner"}
        assert who("serve", f"rehab/models/{task}/versions/abc123") == {"learner"}
        assert who_msg("reply", "ingress", f"rehab/models/{task}/versions/abc123") == {"learner"}
        assert who("subscribe", f"rehab/models/{task}/current") == {"assist-hd2-1", "assist-hd2-2"}
        assert who("query", f"rehab/models/{task}/versions/abc123") == {"assist-hd2-1", "assist-hd2-2"}
    assert who("query", "rehab/models/*/current") == {"assist-hd2-1", "assist-hd2-2"}


@pytest.mark.parametrize("dev", DEVICES)
def test_gateways_publish_and_serve_only_their_own_device(dev):
    other = next(d for d in DEVICES if d != dev)
    for leaf in ("state", "session", "status", "fault"):
        assert who("publish", f"rehab/device/{dev}/{leaf}") == {f"gateway-{dev}"}
    assert who("serve", f"rehab/device/{dev}/trial/*") == {f"gateway-{dev}"}
    assert who_msg("reply", "ingress", f"rehab/device/{dev}/trial/7") == {f"gateway-{dev}"}
    gw = f"gateway-{dev}"
    for leaf in ("state", "session", "status", "fault", "control", "trial/3", "command"):
        key = f"rehab/device/{other}/{leaf}"
        assert not A.allowed(ACL, gw, "put", "ingress", key)
        assert not A.allowed(ACL, gw, "declare_queryable", "ingress", key)
        assert not A.allowed(ACL, gw, "reply", "ingress", key)
    assert not A.allowed(ACL, gw, "put", "ingress", f"rehab/device/{dev}/command")


def test_readers_per_role():
    for dev in DEVICES:
        other = next(d for d in DEVICES if d != dev)
        assist = f"assist-{dev}"
        assert A.can(ACL, assist, "subscribe", f"rehab/device/{dev}/state")
        assert A.can(ACL, assist, "subscribe", f"rehab/device/{dev}/session")
        assert A.can(ACL, assist, "subscribe", "rehab/models/*/current")
        assert A.can(ACL, assist, "query", f"rehab/device/{dev}/trial/4")
        assert not A.can(ACL, assist, "subscribe", f"rehab/device/{other}/state")
        assert not A.can(ACL, assist, "subscribe", "rehab/device/*/state")
        assert not A.can(ACL, assist, "query", f"rehab/device/{other}/trial/4")
        assert who("subscribe", f"rehab/device/{dev}/state") == {assist, "learner", "api"}
        assert who("subscribe", f"rehab/device/{dev}/session") == {assist, "learner", "api"}
        assert who("subscribe", f"rehab/device/{dev}/status") == {"api"}
        assert who("subscribe", f"rehab/device/{dev}/fault") == {"api"}
        assert who("query", f"rehab/device/{dev}/trial/9") == {assist, "learner"}
        assert who("subscribe", f"rehab/assist/{dev}/status") == {"api"}
        assert who("subscribe", f"rehab/assist/{dev}/status/performance") == {"api"}
        assert who("query", f"rehab/assist/{dev}/status/performance") == {"api"}
        assert who("serve", f"rehab/assist/{dev}/status/performance") == {assist}
        assert who("publish", f"rehab/assist/{dev}/status") == {assist}
    for key in ("rehab/device/*/state", "rehab/device/*/session", "rehab/device/*/trial/*"):
        verb = "query" if "trial" in key else "subscribe"
        assert A.can(ACL, "learner", verb, key)
    for leaf in ("status", "fault", "session", "state"):
        assert A.can(ACL, "api", "subscribe", f"rehab/device/*/{leaf}")
    assert who("publish", "rehab/learner/learner-1/status") == {"learner"}


def test_nobody_subscribes_or_queries_everything():
    for key in ("rehab/**", "**", "rehab/device/**", "rehab/device/*/*", "rehab/models/**"):
        assert who("subscribe", key) == set() and who("query", key) == set()
        assert who_msg("declare_subscriber", "ingress", key) == set()


def test_subscribers_receive_without_being_able_to_publish():
    """Every put ingress (ability to publish) is a publish grant; receiving is egress only."""
    perms = A.permissions("rehab", DEVICES)
    table = A.grants_by_subject("rehab", DEVICES)
    for cn, grants in table.items():
        published = {g.key for g in grants if g.verb == "publish"}
        assert set(perms[cn].get(("put", "ingress"), [])) == published
        for g in grants:
            if g.verb == "subscribe" and g.key not in published:
                assert A.allowed(ACL, cn, "put", "egress", g.key.replace("*", "x"))
                assert not A.allowed(ACL, cn, "put", "ingress", g.key.replace("*", "x"))


@pytest.mark.parametrize("cn", ["stranger", "router", "gateway-hd2-3", "assist-*", "Learner", "", None])
def test_an_unknown_identity_is_denied_everything(cn):
    keys = ["rehab/device/hd2-1/command", "rehab/device/hd2-1/state", "rehab/device/hd2-1/control",
            "rehab/models/door/current", "rehab/learner/control", "rehab/alive/gateway/hd2-1",
            "rehab/alive/**", "rehab/**"]  # fmt: skip
    for message, flow, key in itertools.product(A.MESSAGES, A.FLOWS, keys):
        assert not A.allowed(ACL, cn, message, flow, key), (message, flow, key)


def test_liveliness_tokens_only_of_ones_own_identity():
    assert who("token", "rehab/alive/gateway/hd2-1") == {"gateway-hd2-1"}
    assert who("token", "rehab/alive/assist/hd2-2") == {"assist-hd2-2"}
    assert who("token", "rehab/alive/learner/learner-1") == {"learner"}
    assert who("observe", "rehab/alive/**") == {"api"}
    assert who("observe", "rehab/alive/learner/*") == {"api", "assist-hd2-1", "assist-hd2-2"}
    assert who("token", "rehab/alive/api/x") == set()


def test_discovery_lets_publishers_see_the_subscribers_they_need():
    """zenoh's writer-side filtering: a publisher must be told of matching subscribers, even
    wildcard ones (the learner's ``rehab/device/*/state``), and a querier of the queryables."""
    assert A.allowed(ACL, "gateway-hd2-1", "declare_subscriber", "egress", "rehab/device/*/state")
    assert A.allowed(ACL, "gateway-hd2-1", "declare_subscriber", "egress", "rehab/device/hd2-1/state")
    assert A.allowed(ACL, "assist-hd2-1", "declare_subscriber", "egress", "rehab/device/hd2-1/command")
    assert A.allowed(ACL, "learner", "declare_subscriber", "egress", "rehab/models/*/current")
    assert A.allowed(ACL, "api", "declare_queryable", "egress", "rehab/device/hd2-2/control")
    assert A.allowed(ACL, "assist-hd2-1", "declare_queryable", "egress", "rehab/models/*/versions/*")
    # discovery never carries data
    assert not A.allowed(ACL, "gateway-hd2-1", "put", "egress", "rehab/device/hd2-2/state")


def test_every_declaration_of_the_services_is_covered():
    """What gateway/assist/learner/clinic declare (their module docs) is granted to their CN."""
    k = Keys("rehab", "hd2-1")
    needs = {
        "gateway-hd2-1": [("publish", k.state), ("publish", k.session), ("publish", k.fault),
                          ("publish", k.status), ("subscribe", k.command), ("serve", k.control),
                          ("serve", k.trials), ("token", k.alive("gateway", "hd2-1"))],
        "assist-hd2-1": [("publish", k.command), ("publish", k.assist_status),
                         ("publish", f"{k.assist_status}/performance"), ("subscribe", k.session),
                         ("subscribe", "rehab/models/*/current"), ("subscribe", k.state),
                         ("serve", f"{k.assist_status}/performance"),
                         ("token", k.alive("assist", "hd2-1")), ("observe", k.alive_any("learner")),
                         ("query", "rehab/models/*/current"), ("query", "rehab/models/door/current"),
                         ("query", k.model_version("door", "abc")), ("query", k.trial(3))],
        "learner": [("subscribe", k.all_devices("session")), ("subscribe", k.all_devices("state")),
                    ("serve", k.learner_control), ("serve", "rehab/models/*/versions/*"),
                    ("serve", "rehab/models/*/current"), ("token", k.alive("learner", "learner-1")),
                    ("publish", "rehab/learner/learner-1/status"), ("publish", k.model_current("door")),
                    ("query", Keys("rehab", "hd2-2").trial(5))],
        "api": [("observe", "rehab/alive/**"), ("observe", k.alive("gateway", "hd2-1")),
                ("observe", k.alive_any("learner")), ("subscribe", k.all_devices("status")),
                ("subscribe", k.all_devices("fault")), ("subscribe", k.all_devices("session")),
                ("subscribe", "rehab/assist/*/status"), ("subscribe", "rehab/assist/*/status/performance"),
                ("subscribe", k.state), ("query", f"{k.assist_status}/performance"),
                ("query", k.control), ("query", k.learner_control)],
    }  # fmt: skip
    for cn, wanted in needs.items():
        for verb, key in wanted:
            assert A.can(ACL, cn, verb, key), (cn, verb, key)


def test_identity_roles():
    assert A.identity_role("gateway-hd2-1", DEVICES) == ("gateway", "hd2-1")
    assert A.identity_role("assist-hd2-2", DEVICES) == ("assist", "hd2-2")
    assert A.identity_role("learner", DEVICES) == ("learner", None)
    assert A.identity_role("assist-hd2-3", DEVICES) is None
    with pytest.raises(ValueError):
        A.role_grants("gateway", Keys("rehab"))
    with pytest.raises(ValueError):
        A.role_grants("admin", Keys("rehab"))


def test_the_decision_model_follows_zenohs_rules():
    acl = {"enabled": True, "default_permission": "deny",
           "rules": [{"id": "a", "permission": "allow", "flows": ["ingress"], "messages": ["put"],
                      "key_exprs": ["x/**"]},
                     {"id": "d", "permission": "deny", "flows": ["ingress"], "messages": ["put"],
                      "key_exprs": ["x/secret"]}],
           "subjects": [{"id": "s", "cert_common_names": ["alice"]}],
           "policies": [{"id": "p", "rules": ["a", "d"], "subjects": ["s"]}]}  # fmt: skip
    assert A.allowed(acl, "alice", "put", "ingress", "x/y/z")
    assert not A.allowed(acl, "alice", "put", "ingress", "x/secret")  # deny beats allow
    assert not A.allowed(acl, "alice", "put", "egress", "x/y")  # other flow
    assert not A.allowed(acl, "alice", "put", "ingress", "**")  # the rule must include the key
    assert not A.allowed(acl, "bob", "put", "ingress", "x/y")  # default
    assert A.allowed({**acl, "default_permission": "allow"}, "bob", "query", "egress", "q")
    assert A.allowed({**acl, "enabled": False}, "bob", "put", "ingress", "x/secret")


# -- rehab router: ACL on with TLS, refused without ------------------------------------------
def _router_args(argv):
    import argparse

    from wire import router_main

    parser = argparse.ArgumentParser()
    router_main.add_arguments(parser)
    return parser.parse_args(argv)


def test_router_turns_the_acl_on_with_tls_and_refuses_it_without(tmp_path, capsys):
    from wire import router_main
    from wire.errors import InvalidSettingsError
    from wire.pki import throwaway_pki

    p = throwaway_pki(tmp_path, ["router", "gateway-hd2-1", "assist-hd2-2"])
    args = _router_args(p.args("router") + ["--acl-devices", "hd2-1,hd2-3", "--acl-devices", "hd2-1",
                                            "--acl-pki", str(tmp_path)])  # fmt: skip
    assert router_main.acl_devices(args) == ["hd2-1", "hd2-3", "hd2-2"]
    settings = NetworkSettings.from_args(args, {}, default_mode="router")
    assert settings.listen == ("tls/127.0.0.1:7447",)
    acl = router_main.access_control_for(settings, router_main.acl_devices(args))
    assert acl == A.router_access_control("rehab", ["hd2-1", "hd2-3", "hd2-2"])
    # TLS alone: still on (default deny), only learner and api granted
    assert router_main.access_control_for(settings, []) == A.router_access_control("rehab", [])
    plain = NetworkSettings.from_args(_router_args([]), {}, default_mode="router")
    assert router_main.access_control_for(plain, []) is None
    with pytest.raises(InvalidSettingsError, match="needs TLS"):
        router_main.access_control_for(plain, ["hd2-1"])
    assert router_main.run(_router_args(["--acl-devices", "hd2-1"])) == 2
    assert "no TLS certificates configured" in capsys.readouterr().err  # secure by default
    assert router_main.run(_router_args(["--insecure", "--acl-devices", "hd2-1"])) == 2
    assert "needs TLS" in capsys.readouterr().err
    assert router_main.run(_router_args(p.args("router") + ["--acl-devices", "bad/id"])) == 2
    assert router_main.run(_router_args(p.args("router") + ["--acl-devices", "hd2-1", "--acl-print"])) == 0
    import json

    assert json.loads(capsys.readouterr().out) == A.router_access_control("rehab", ["hd2-1"])


# -- the gateway's own listener for its assist (the direct link) -----------------------------
LINK = A.device_link_access_control("rehab", "hd2-1")
K1 = Keys("rehab", "hd2-1")


def test_the_link_lets_only_its_assist_take_state_and_give_commands():
    assert LINK["enabled"] is True and LINK["default_permission"] == "deny"
    assert who("subscribe", K1.state, LINK) == {"assist-hd2-1", "router"}
    assert who("publish", K1.command, LINK) == {"assist-hd2-1", "router"}
    # the assist learns the gateway's command subscriber (writer-side filtering), nothing more
    assert A.allowed(LINK, "assist-hd2-1", "declare_subscriber", "egress", K1.command)


@pytest.mark.parametrize("cn", ["assist-hd2-1", "assist-hd2-2", "gateway-hd2-2", "learner", "api", "stranger", None])
def test_over_the_link_nobody_but_the_router_reaches_anything_else(cn):
    others = [K1.control, K1.trial(1), K1.session, K1.status, K1.fault, Keys("rehab", "hd2-2").command,
              "rehab/learner/control", "rehab/models/door/current", K1.alive("gateway", "hd2-1")]
    for key in others:
        for message, flow in itertools.product(A.MESSAGES, A.FLOWS):
            assert not A.allowed(LINK, cn, message, flow, key), (cn, message, flow, key)
    if cn != "assist-hd2-1":
        for message, flow in itertools.product(A.MESSAGES, A.FLOWS):
            assert not A.allowed(LINK, cn, message, flow, K1.state)
            assert not A.allowed(LINK, cn, message, flow, K1.command)
    # the assist may read the state and write commands, never the other way round
    assert not A.allowed(LINK, "assist-hd2-1", "put", "ingress", K1.state)
    assert not A.allowed(LINK, "assist-hd2-1", "put", "egress", K1.command)


def test_the_router_keeps_everything_it_had_and_zenoh_accepts_it_in_a_peer_config():
    for key in (K1.control, K1.session, K1.trial(3), K1.alive("gateway", "hd2-1"), K1.state):
        assert all(A.allowed(LINK, "router", m, f, key) for m, f in itertools.product(A.MESSAGES, A.FLOWS))
    settings = NetworkSettings(mode="peer", connect=(), listen=("tcp/127.0.0.1:0",))
    cfg = settings.to_zenoh_config({"access_control": LINK})
    assert '"default_permission":"deny"' in cfg.get_json("access_control")
