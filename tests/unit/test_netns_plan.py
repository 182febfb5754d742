"""The three-host plan (names, addresses, ``ip`` commands) and stale-namespace detection (pure)."""

from __future__ import annotations

import pytest

from rehab.netns import HostPlan, stale_namespaces


def test_three_hosts_on_one_bridge_with_private_addresses():
    plan = HostPlan(run_id=4242)
    assert [(h.role, h.netns, h.address) for h in plan.hosts] == [
        ("device-pc", "rhnt-4242-device-pc", "10.231.0.1"),
        ("edge-box", "rhnt-4242-edge-box", "10.231.0.2"),
        ("server", "rhnt-4242-server", "10.231.0.3"),
    ]
    assert plan.bridge_netns == "rhnt-4242-bridge"
    cmds = [" ".join(c) for c in plan.up_commands()]
    assert cmds[0] == "ip netns add rhnt-4242-bridge"
    assert "ip -n rhnt-4242-bridge link add v2 type veth peer name eth0 netns rhnt-4242-server" in cmds
    assert "ip -n rhnt-4242-server addr add 10.231.0.3/24 dev eth0" in cmds
    assert all(c.startswith("ip ") for c in cmds)
    # every namespace made is removed; nothing touches the root namespace's links or addresses
    added = {c.split()[-1] for c in cmds if c.startswith("ip netns add")}
    assert added == set(plan.namespaces) == {c[-1] for c in plan.down_commands()}
    assert not [c for c in cmds if " addr " in c and not c.startswith("ip -n ")]
    assert plan.host("server").address == "10.231.0.3"
    with pytest.raises(KeyError, match="no host 'router'"):
        plan.host("router")


@pytest.mark.parametrize("bad", [{"subnet": "8.8.8.0/24"}, {"subnet": "10.0.0.0/30"},
                                 {"roles": ("a", "a")}, {"roles": ("bridge",)}, {"prefix": "a-b"},
                                 {"roles": ("Edge Box",)}, {"run_id": -1}])  # fmt: skip
def test_bad_plans_are_refused(bad):
    with pytest.raises(ValueError):
        HostPlan(**bad)


def test_stale_namespaces_are_those_of_a_run_whose_process_is_gone():
    names = ["rhnt-100-server", "rhnt-100-bridge", "rhnt-200-edge-box", "rhnt-300-server",
             "other-100-server", "rhnt-x-server", "rhnt-100"]
    alive = {200}.__contains__
    assert stale_namespaces(names, "rhnt", alive, own_pid=300) == ["rhnt-100-server", "rhnt-100-bridge"]


def test_without_root_the_reason_says_so_before_trying_anything(monkeypatch):
    import rehab.netns as netns

    monkeypatch.setattr(netns.sys, "platform", "linux")
    monkeypatch.setattr(netns.os, "geteuid", lambda: 1000)
    monkeypatch.setattr(netns, "_ip", lambda *a, **k: pytest.fail("must not run ip without root"))
    assert netns.unavailable_reason() == "network namespaces need root (ip netns add)"
    monkeypatch.setattr(netns.sys, "platform", "darwin")
    assert "need Linux" in netns.unavailable_reason()
