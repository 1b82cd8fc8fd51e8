"""The campaign on a Dask LocalCluster bound to loopback equals the serial run exactly."""

from __future__ import annotations

from urllib.parse import urlparse

import pytest

pytest.importorskip("distributed")

pytestmark = pytest.mark.cluster

from optislip import cosim  # noqa: E402
from optislip.cosim.campaign import local_cluster  # noqa: E402
from optislip.cosim.metrics import json_safe  # noqa: E402

SCENARIO = 'name = "S-D-short"\nv0 = 15.0\n[[segments]]\nsurface = "snow"\nuntil_time = 0.5\n[[segments]]\nsurface = "dry_asphalt"\n'


def _host(address: str) -> str:
    return urlparse(address if "://" in address else f"tcp://{address}").hostname or ""


def _port(address: str) -> int:
    return urlparse(address if "://" in address else f"tcp://{address}").port or 0


def _listen_hosts(port: int) -> set[str]:
    """Local addresses of the sockets listening on ``port``, from the kernel's tables (Linux)."""
    hosts = set()
    for table in ("/proc/net/tcp", "/proc/net/tcp6"):
        try:
            lines = open(table).read().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            local, state = line.split()[1], line.split()[3]
            addr, hexport = local.split(":")
            if state == "0A" and int(hexport, 16) == port:  # 0A = LISTEN
                hosts.add(addr)
    return hosts


def test_dask_campaign_equals_serial_and_binds_loopback(tmp_path):
    scen = tmp_path / "scen"
    scen.mkdir()
    (scen / "sd.toml").write_text(SCENARIO)
    opts = dict(estimators=("rls", "oracle"), controllers=("smc",), open_loop=True, progress=False)
    try:
        from optislip.cosim.fmus import ensure_fmus

        ensure_fmus(["rls_estimator"], 2)
    except Exception as exc:  # noqa: BLE001
        pytest.skip(f"rls_estimator FMU not buildable yet: {exc}")
    serial = cosim.run_campaign(str(scen), out_dir=tmp_path / "serial", **opts)
    with local_cluster(2, dashboard=True) as cluster:  # the dashboard only when asked for (--dashboard)
        # scheduler, every worker and the dashboard listen on 127.0.0.1 only
        assert _host(cluster.scheduler_address) == "127.0.0.1"
        assert _host(cluster.dashboard_link) == "127.0.0.1"
        info = cluster.scheduler_info
        assert info["workers"] and all(_host(addr) == "127.0.0.1" for addr in info["workers"])
        for sock in cluster.scheduler.listeners:
            assert _host(sock.contact_address) == "127.0.0.1"
        # and the kernel agrees: each of these ports listens on 127.0.0.1 only (0100007F), not 0.0.0.0 / ::
        addresses = [cluster.scheduler_address, cluster.dashboard_link, *info["workers"],
                     *(w.get("nanny") for w in info["workers"].values() if w.get("nanny"))]
        if __import__("os").path.exists("/proc/net/tcp"):
            for addr in addresses:
                assert _listen_hosts(_port(addr)) == {"0100007F"}, (addr, _listen_hosts(_port(addr)))
        dask_res = cosim.run_campaign(str(scen), scheduler=cluster.scheduler_address, out_dir=tmp_path / "dask",
                                      **opts)
    # NaN == NaN is false: compare the strict-JSON form (NaN → None)
    clean = lambda runs: [json_safe({k: v for k, v in r.items() if k != "wall_s"}) for r in runs]  # noqa: E731
    assert len(serial.runs) == 3  # open loop RLS, SMC x (RLS, oracle)
    assert clean(dask_res.runs) == clean(serial.runs)
    assert (tmp_path / "dask" / "runs.csv").read_text().count("\n") == 4
