"""Plain Zenoh beyond loopback is refused unless asked for (#41): every server and `pact up`
check the endpoints they would listen on, from flags or a config file, before opening Zenoh."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from server.launch import StackPlan
from server.transport import ZenohOptions, check_exposure, plain_beyond_loopback

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize(
    ("endpoint", "exposed"),
    [
        ("tcp/0.0.0.0:7447", True),
        ("tcp/[::]:7447", True),
        ("udp/10.0.0.5:7447", True),
        ("tcp/192.168.1.2:7447#iface=eth0", True),
        ("tcp/127.0.0.1:7447", False),
        ("tcp/127.0.0.2:0", False),
        ("tcp/localhost:7447", False),
        ("tcp/[::1]:7447", False),
        ("tls/0.0.0.0:7447", False),
        ("quic/[::]:7447", False),
    ],
)
def test_which_endpoints_take_plain_zenoh_from_other_machines(endpoint, exposed):
    assert plain_beyond_loopback([endpoint]) == ([endpoint] if exposed else [])


def test_a_config_file_without_endpoints_means_zenohs_default_every_interface(tmp_path):
    config = tmp_path / "router.json5"
    config.write_text('{ mode: "router" }')
    with pytest.raises(SystemExit, match=r"tcp/\[::\]:7447 would take plain Zenoh.*--insecure"):
        check_exposure(ZenohOptions(mode="router", config_file=config), insecure=False)
    check_exposure(ZenohOptions(mode="router", config_file=config), insecure=True)
    check_exposure(ZenohOptions(mode="router", listen=["tcp/127.0.0.1:7447"]), insecure=False)


def test_servers_refuse_it_in_one_line_and_pact_up_passes_insecure_on():
    for argv in (["serve", "router", "--listen", "tcp/0.0.0.0:7447"],
                 ["up", "--bundle", str(ROOT / "model"), "--endpoint", "tcp/0.0.0.0:7447"]):  # fmt: skip
        run = subprocess.run([sys.executable, "-m", "pact", *argv], capture_output=True, text=True, timeout=60)
        assert run.returncode != 0 and "Traceback" not in run.stderr, run.stderr[-2000:]
        (line,) = run.stderr.strip().splitlines()
        assert line.startswith("error: tcp/0.0.0.0:7447 would take plain Zenoh") and "--insecure" in line
    plan = StackPlan(ROOT / "model", "tcp/0.0.0.0:7447", insecure=True)
    assert plan.command("backbone")[-1] == "--insecure"
    assert all("--insecure" not in plan.command(n) for n in plan.names() if n != "backbone")  # loopback only


def test_a_peer_given_only_where_to_connect_listens_on_loopback_not_zenohs_default():
    """Zenoh's peer default is tcp/[::]:0, every interface: a head or robot started with only
    --connect would take plain Zenoh from the network."""
    import json

    from server.transport import EPHEMERAL_ENDPOINT

    options = ZenohOptions(connect=["tcp/127.0.0.1:7447"])
    assert json.loads(options.config().get_json("listen/endpoints")) == [EPHEMERAL_ENDPOINT]
    check_exposure(options, insecure=False)
