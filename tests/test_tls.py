"""The locked-down transport (deploy/zenoh/tls): a real `v2i router` subprocess that accepts only
TLS with client certificates of the deployment's CA and applies its access control by certificate
name. `v2i launch` drives an RSU and a vehicle over it; a client without a certificate, or with
one of another CA, cannot open a session; a vehicle identity cannot pose as an RSU."""

from __future__ import annotations

import json
import os
import stat
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
import zenoh
from cryptography import x509

from shared.launch import RsuSpec, Scenario, VehicleSpec, cli, launch
from shared.transport.certs import make_deployment
from shared.transport.session import TransportConfigError, deploy_config, open_session
from tests.test_system import CHECKPOINT, SEQUENCE, frames, free_port, unseen  # noqa: F401


@pytest.fixture(scope="module")
def pki(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The deployment's CA, certificates and configs: one RSU, two vehicles."""
    out = tmp_path_factory.mktemp("pki")
    make_deployment(out, ["rsu0"], ["veh0", "veh1"], days=1)
    return out


@pytest.fixture(scope="module")
def router(pki: Path) -> Iterator[str]:
    """The endpoint of a real `v2i router` on the generated TLS + ACL config, once it listens."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    argv = cli("router", "--config", pki / "router.json5", "--listen", endpoint)
    proc = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        line = proc.stdout.readline()  # its session is open (listening) once it says so
        assert line.startswith("router up"), line + proc.stdout.read()
        yield endpoint
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def session(pki: Path, stem: str, endpoint: str) -> zenoh.Session:
    """A client session on the generated config of identity ``stem`` (e.g. ``vehicle-veh0``)."""
    return open_session(pki / f"{stem}.json5", connect=[endpoint])


def waits_for(predicate: Callable[[], bool], timeout_s: float) -> bool:
    deadline = time.time() + timeout_s
    while not predicate() and time.time() < deadline:
        time.sleep(0.02)
    return predicate()


def test_generated_keys_are_private_and_the_router_certificate_names_loopback(pki: Path) -> None:
    keys = sorted(pki.glob("*.key"))
    assert [k.name for k in keys] == ["router.key", "rsu-rsu0.key", "vehicle-veh0.key", "vehicle-veh1.key"]
    assert all(stat.S_IMODE(os.stat(k).st_mode) == 0o600 for k in keys)
    assert not (pki / "ca.key").exists()  # nobody can issue another identity from this folder
    cert = x509.load_pem_x509_certificate((pki / "router.pem").read_bytes())
    names = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert "localhost" in names.get_values_for_type(x509.DNSName)
    assert [str(ip) for ip in names.get_values_for_type(x509.IPAddress)] == ["127.0.0.1"]
    rsu = x509.load_pem_x509_certificate((pki / "rsu-rsu0.pem").read_bytes())
    assert rsu.subject.rfc4514_string() == "CN=rsu:rsu0"
    router_config = (pki / "router.json5").read_text()
    assert '["rsu:rsu0"]' in router_config and '["vehicle:veh0", "vehicle:veh1"]' in router_config


def test_a_launch_over_mtls_drives_and_fuses_rsu_frames(unseen: Path, tmp_path: Path) -> None:  # noqa: F811
    """`v2i launch` with `tls: true`: this run's certificates, a TLS-only router with its access
    control, an RSU and a vehicle on their own identities."""
    scenario = Scenario(
        name="tls",
        data=unseen,
        checkpoint=CHECKPOINT,
        port=free_port(),
        tls=True,
        start_delay_s=15,
        timeout_s=120,
        rsus=[RsuSpec(sequence=SEQUENCE)],
        vehicles=[VehicleSpec(sequence=SEQUENCE, deadline_ms=2000)],
    )
    summary = launch(scenario, tmp_path)
    assert summary["exit_codes"] == [0, 0], (tmp_path / "vehicle0.log").read_text()[-2000:]
    assert summary["tls"] and "tls/127.0.0.1" in (tmp_path / "router.log").read_text()
    assert (tmp_path / "tls" / "rsu-rsu0.json5").is_file()
    assert summary["rsus"][0]["published"] == 12
    got = frames(tmp_path / "vehicle0" / "frames.jsonl")
    fused = [f for f in got if f["rsu"] is not None]
    assert len(got) == 12 and len(fused) >= 8, f"{len(fused)} of {len(got)} frames fused"
    report = summary["vehicles"][0]
    assert report["rsu_messages"]["used"] >= 8 and report["rsu_messages"]["rejected"] == {}
    assert report["tiles"]["used"] >= 1  # the ground tiles come through the router too


def client_config(pki: Path, endpoint: str, cert_of: Path | None) -> zenoh.Config:
    """vehicle-veh0's config, trusting the router's CA, with its client certificate replaced by
    ``cert_of``'s vehicle-veh0 (another deployment's) or removed (None)."""
    config = zenoh.Config.from_file(str(pki / "vehicle-veh0.json5"))
    config.insert_json5("connect/endpoints", json.dumps([endpoint]))
    for what, ext in (("certificate", "pem"), ("private_key", "key")):
        value = json.dumps(str(cert_of / f"vehicle-veh0.{ext}")) if cert_of is not None else "null"
        config.insert_json5(f"transport/link/tls/connect_{what}", value)
    return config


def test_a_client_without_a_certificate_of_the_ca_cannot_open_a_session(
    pki: Path, router: str, tmp_path: Path
) -> None:
    other = tmp_path / "other-ca"
    make_deployment(other, ["rsu0"], ["veh0"], days=1)  # same names, another CA
    with session(pki, "vehicle-veh0", router):  # the same config with its own certificate opens
        pass
    for label, config in (
        ("no certificate", client_config(pki, router, None)),
        ("another CA's certificate", client_config(pki, router, other)),
    ):
        started = time.time()
        with pytest.raises(zenoh.ZError, match="Unable to connect"):
            zenoh.open(config).close()
        assert time.time() - started < 10, f"{label}: refused at the handshake, not after a timeout"
    # no cleartext way in: the shipped (tcp) vehicle config, on the router's port
    with pytest.raises(TransportConfigError, match="cannot open zenoh session"):
        open_session(deploy_config("vehicle"), connect=[router.replace("tls/", "tcp/")]).close()


def test_the_router_acl_lets_each_identity_act_only_in_its_role(pki: Path, router: str) -> None:
    """veh0 tries to publish, serve meta and declare a token on RSU keys, rsu0 does the same for
    real; veh1 sees rsu0's and never veh0's. The region "acl" keeps it apart from the drive test."""
    bev: list[bytes] = []
    alive: list[str] = []
    lock = threading.Lock()

    def on_bev(sample: zenoh.Sample) -> None:
        with lock:
            bev.append(sample.payload.to_bytes())

    def on_alive(sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            with lock:
                alive.append(str(sample.key_expr))

    def meta_of(rsu_id: str) -> list[bytes]:
        replies = veh1.get(f"v2i/acl/{rsu_id}/meta", timeout=1.0)
        return [r.ok.payload.to_bytes() for r in replies if r.ok is not None]

    with (
        session(pki, "rsu-rsu0", router) as rsu,
        session(pki, "vehicle-veh0", router) as veh0,
        session(pki, "vehicle-veh1", router) as veh1,
    ):
        subscribers = [
            veh1.declare_subscriber("v2i/acl/*/bev", on_bev),
            veh1.liveliness().declare_subscriber("v2i/acl/*/alive", on_alive, history=True),
        ]
        handles = [
            rsu.liveliness().declare_token("v2i/acl/rsu0/alive"),
            veh0.liveliness().declare_token("v2i/acl/rsu1/alive"),
            rsu.declare_queryable("v2i/acl/rsu0/meta", lambda q: q.reply("v2i/acl/rsu0/meta", b"rsu0 meta")),
            veh0.declare_queryable("v2i/acl/rsu1/meta", lambda q: q.reply("v2i/acl/rsu1/meta", b"fake meta")),
        ]
        publisher = rsu.declare_publisher("v2i/acl/rsu0/bev")

        def real_arrived() -> bool:
            veh0.put("v2i/acl/rsu0/bev", b"forged")  # straight to the router: no write filtering
            publisher.put(b"real")
            with lock:
                return b"real" in bev

        assert waits_for(real_arrived, 10), "an RSU identity's frames reach the vehicles"
        time.sleep(0.5)  # time for any forged frame put before the last real one
        with lock:
            assert b"forged" not in bev, "a vehicle identity's put on an RSU key reaches nobody"
        assert waits_for(lambda: "v2i/acl/rsu0/alive" in alive, 5), "the RSU's liveliness token is seen"
        assert meta_of("rsu0") == [b"rsu0 meta"]
        assert meta_of("rsu1") == [], "a vehicle's queryable on an RSU key answers nobody"
        with lock:
            assert alive == ["v2i/acl/rsu0/alive"], "a vehicle's token on an RSU key is never seen"
        for handle in [*handles, *subscribers, publisher]:
            handle.undeclare()
