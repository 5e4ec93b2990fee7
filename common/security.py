"""Deployment security for the bus: mutual TLS identities and the access-control table.

See docs/security.md and docs/design.md §5. Every process on a secured bus has one
identity, its role, as the common name of its X.509 certificate, signed by the mission's CA;
every zenoh node speaks TLS only, demands such a certificate (mTLS) and applies the same ACL,
keyed by the neighbour's certificate name, to what it receives. `apply` (the end of
`common.bus.zenoh_config`) reads ISOBATH_ZENOH_IDENTITY (the role) and ISOBATH_ZENOH_PKI
(ca.pem, <role>.pem, <role>.key); ISOBATH_ZENOH_CONFIG names the ACL. `ROLES`, built from
`proto.keys`, is the one statement of who may publish and serve what: `python -m
common.security config` renders `configs/zenoh/field.json5` from it and `python -m
common.security pki DIR` makes a CA and a certificate for every role (openssl). The TCP link
to the vehicle computer (proto/LINK.md) is mutual TLS with the same CA when [vehicle] tls
is on: `link_context` and `link_wrap`, the gateway and vehicle certificates.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import shutil
import socket
import ssl
import stat
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import zenoh

from domain.config import ConfigError, VehicleTable
from proto import keys

log = logging.getLogger("isobath")

ENV_IDENTITY = "ISOBATH_ZENOH_IDENTITY"
ENV_PKI = "ISOBATH_ZENOH_PKI"
DEFAULT_PKI = "/etc/isobath/pki"
CA_NAME = "ca"   # ca.pem (public, on every node); ca.key stays off the board

_V = "VEHICLE"   # placeholder vehicle id, replaced by the `*` chunk in ACL key expressions


def _any_vehicle(key_fn: Callable[..., str], *args: str) -> str:
    """A `proto.keys` key with the vehicle chunk as `*` (the ACL holds for every vehicle)."""
    key = key_fn(*args, _V)
    prefix = f"auv/{_V}/"
    assert key.startswith(prefix), key
    return "auv/*/" + key[len(prefix):]


@dataclass(frozen=True)
class Role:
    """What one identity may put on the bus and which queryables it may serve. Every bus
    service also puts its heartbeat and holds its liveliness token (`bus.Runtime.run`)."""

    publishes: tuple[Callable[..., str], ...] = ()
    serves: tuple[Callable[..., str], ...] = ()
    bus_service: bool = True


# Derived from services/*/node.py (rt.publisher / rt.queryable) and common/bus.py (Runtime).
ROLES: dict[str, Role] = {
    "router": Role(),                        # plus forwarding: see `acl()`
    "gateway": Role(publishes=(keys.nav, keys.dvl, keys.vehicle_event)),
    "navigation": Role(publishes=(keys.soundings, keys.vehicle_event),   # + clock, degraded
                       serves=(keys.soundings_history,)),
    "mapping": Role(publishes=(keys.map_samples, keys.map_watermark, keys.map_grid,
                               keys.map_isobath, keys.map_model, keys.vehicle_event),
                    serves=(keys.map_predict, keys.map_snapshot)),
    "planner": Role(publishes=(keys.plan_segment, keys.plan_epoch, keys.plan_bound),
                    serves=(keys.plan_records,)),
    "logger": Role(serves=(keys.log_recent,)),
    "sim": Role(),                           # simulation only: heartbeat and token
    "shore": Role(bus_service=False),        # read-only: subscribe, query, liveliness
}

READ = ["declare_subscriber", "query", "declare_liveliness_subscriber", "liveliness_query"]
WRITE = ["put", "declare_queryable", "reply", "liveliness_token"]
ALL = ["put", "delete", *READ, "declare_queryable", "reply", "liveliness_token"]


class SecurityError(Exception):
    """A secured configuration that cannot work; the message says what to set."""


def _allow(rule_id: str, messages: list[str], key_exprs: list[str],
           flow: str = "ingress") -> dict[str, Any]:
    return {"id": rule_id, "permission": "allow", "flows": [flow], "messages": messages,
            "key_exprs": key_exprs}


def acl(roles: dict[str, Role] | None = None) -> dict[str, Any]:
    """The zenoh `access_control` section: default deny; everything may leave (egress is
    not where a rogue is stopped); on ingress every identity may read `auv/**`, each role
    may put, serve and hold a token only on its own keys, and the router may forward
    anything under `auv/**` (it applied these rules when the message entered it)."""
    roles = ROLES if roles is None else roles
    rules = [_allow("egress", ALL, ["**"], flow="egress"),
             _allow("read", READ, [keys.all_keys()]),
             _allow("router-forward", WRITE, [keys.all_keys()])]
    subjects: list[dict[str, Any]] = [{"id": "everyone"}]
    policies: list[dict[str, Any]] = [
        {"id": "egress", "rules": ["egress"], "subjects": ["everyone"]},
        {"id": "read", "rules": ["read"], "subjects": list(roles)},
        {"id": "router-forward", "rules": ["router-forward"], "subjects": ["router"]},
    ]
    for name, role in roles.items():
        subjects.append({"id": name, "cert_common_names": [name]})
        own: list[dict[str, Any]] = []
        puts = [_any_vehicle(k) for k in role.publishes]
        if role.bus_service:
            puts.append(_any_vehicle(keys.heartbeat, name))
        if puts:
            own.append(_allow(f"{name}-publish", ["put"], puts))
        if role.serves:
            own.append(_allow(f"{name}-serve", ["declare_queryable", "reply"],
                              [_any_vehicle(k) for k in role.serves]))
        if role.bus_service:
            own.append(_allow(f"{name}-alive", ["liveliness_token"],
                              [_any_vehicle(keys.health, name)]))
        if own:
            rules += own
            policies.append({"id": name, "rules": [r["id"] for r in own], "subjects": [name]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}


def render_field_config() -> str:
    """`configs/zenoh/field.json5`, exactly as committed (JSON is valid JSON5): TLS only, no
    multicast, the ACL. Identity (certificate paths) comes from the environment (`apply`)."""
    head = ("// isobath deployment zenoh config: TLS only, access control by certificate "
            "name.\n// GENERATED by `python -m common.security config` from ROLES in "
            "common/security.py:\n// edit ROLES and regenerate, do not edit by hand. "
            "See docs/security.md.\n")
    conf = {"scouting": {"multicast": {"enabled": False}},
            "transport": {"link": {"protocols": ["tls"]}}, "access_control": acl()}
    return head + _render(conf) + "\n"


def _render(obj: Any, pad: str = "") -> str:
    """JSON, one field per line, lists of strings on one line (readable, diffable)."""
    inner = pad + "  "
    if isinstance(obj, dict):
        items = [f"{inner}{json.dumps(k)}: {_render(v, inner)}" for k, v in obj.items()]
        return "{\n" + ",\n".join(items) + f"\n{pad}}}" if items else "{}"
    if isinstance(obj, list) and any(isinstance(v, (dict, list)) for v in obj):
        return "[\n" + ",\n".join(inner + _render(v, inner) for v in obj) + f"\n{pad}]"
    return json.dumps(obj)


# -- a process's identity ---------------------------------------------------------------
def _upgrade_endpoints(conf: zenoh.Config, path: str) -> None:
    """tcp/ endpoints become tls/ at the same address (the shared flags and the peer's
    default `tcp/127.0.0.1:0` keep working); other protocols are left to be refused."""
    raw = json.loads(conf.get_json(path))

    def up(eps: list[str]) -> list[str]:
        return ["tls/" + e[4:] if e.startswith("tcp/") else e for e in eps]
    new = {m: up(v) for m, v in raw.items()} if isinstance(raw, dict) else up(raw or [])
    if new != raw:
        conf.insert_json5(path, json.dumps(new))


def secure(conf: zenoh.Config, identity: str, pki: str | Path) -> zenoh.Config:
    """Make `conf` a TLS-only session presenting `identity`'s certificate (mTLS) and
    trusting only the CA in `pki`. Returns `conf`."""
    if identity not in ROLES:
        log.warning("identity %r is not a role of the ACL (%s): it may only read",
                    identity, ", ".join(ROLES))
    d = Path(pki)
    files = {"ca": d / f"{CA_NAME}.pem", "cert": d / f"{identity}.pem",
             "key": d / f"{identity}.key"}
    missing = [str(p) for p in files.values() if not p.is_file()]
    if missing:
        raise SecurityError(f"{ENV_IDENTITY}={identity}: missing {', '.join(missing)} "
                            f"(make them with `python -m common.security pki DIR`)")
    mode = files["key"].stat().st_mode
    if mode & (stat.S_IRWXG | stat.S_IRWXO):
        log.warning("%s is readable by others (mode %o): chmod 600 it", files["key"],
                    mode & 0o777)
    tls = {"root_ca_certificate": files["ca"], "listen_certificate": files["cert"],
           "listen_private_key": files["key"], "connect_certificate": files["cert"],
           "connect_private_key": files["key"]}
    for k, p in tls.items():
        conf.insert_json5(f"transport/link/tls/{k}", json.dumps(str(p.resolve())))
    # both ends must enable mTLS; a connector without it silently presents no certificate
    conf.insert_json5("transport/link/tls/enable_mtls", "true")
    conf.insert_json5("transport/link/protocols", '["tls"]')
    for path in ("connect/endpoints", "listen/endpoints"):
        _upgrade_endpoints(conf, path)
    return conf


def apply(conf: zenoh.Config) -> None:
    """The hook in `common.bus.zenoh_config`: with ISOBATH_ZENOH_IDENTITY set, secure the
    session (`secure`) and insist on an ACL; without it, insist that the config has none
    (an ACL without an identity only makes a service that cannot talk)."""
    identity = os.environ.get(ENV_IDENTITY, "").strip()
    acl_on = json.loads(conf.get_json("access_control/enabled") or "false") is True
    if not identity:
        if acl_on:
            raise SecurityError(f"the zenoh config enables access control: set "
                                f"{ENV_IDENTITY} (this service's role) and {ENV_PKI}")
        return
    if not acl_on:
        raise SecurityError(f"{ENV_IDENTITY} is set but the zenoh config has no access "
                            f"control: set ISOBATH_ZENOH_CONFIG=configs/zenoh/field.json5")
    secure(conf, identity, os.environ.get(ENV_PKI) or DEFAULT_PKI)
    log.info("zenoh: TLS only, identity %s, ACL on", identity)


def client_config(connect: list[str], identity: str, pki: str | Path, *,
                  mode: str = "client", enforce: bool = True) -> zenoh.Config:
    """A secured session for a tool or a shore station: multicast scouting off, a peer
    listens on an ephemeral loopback port. `enforce` loads the ACL too: a node only
    filters what *it* receives, so a peer without it takes any mission identity's messages
    from a direct link (a client's only link is the router, which enforces)."""
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(mode))
    conf.insert_json5("connect/endpoints", json.dumps(connect))
    conf.insert_json5("listen/endpoints",
                      json.dumps(["tls/127.0.0.1:0"] if mode == "peer" else []))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if enforce:
        conf.insert_json5("access_control", json.dumps(acl()))
    return secure(conf, identity, pki)


# -- the vehicle link (proto/LINK.md "Authentication") ------------------------------------
ENV_VEHICLE_TLS = "ISOBATH_VEHICLE_TLS"
#: the link's two ends: the role whose certificate an end presents -> the peer's role
LINK_PEER = {"gateway": "vehicle", "vehicle": "gateway"}
#: the certificates `make_pki` issues by default: every role of the ACL and of the link
PKI_ROLES = list(dict.fromkeys([*ROLES, *LINK_PEER]))


def link_overrides() -> dict[str, dict[str, Any]]:
    """ISOBATH_VEHICLE_TLS=true|false (the field configuration) over [vehicle] tls."""
    v = os.environ.get(ENV_VEHICLE_TLS, "").strip()
    word = {"1": True, "true": True, "0": False, "false": False}.get(v.lower(), v)
    return {"vehicle": {"tls": word}} if v else {}


class _LinkSocket(ssl.SSLSocket):
    """An end of the link read by one thread while another writes or hangs up: shutdown()
    keeps the TLS object (the stdlib's drops it), and a read or write that loses the race
    with close() fails as the OSError a plain socket's would, not a ValueError."""

    def shutdown(self, how: int) -> None:
        socket.socket.shutdown(self, how)

    def recv(self, bufsize: int, flags: int = 0) -> bytes:
        try:
            return super().recv(bufsize, flags)
        except (ValueError, AttributeError) as e:
            raise OSError(f"link closed: {e}") from None

    def sendall(self, data: Any, flags: int = 0) -> None:
        try:
            super().sendall(data, flags)
        except (ValueError, AttributeError) as e:
            raise OSError(f"link closed: {e}") from None


def link_context(vehicle: VehicleTable, role: str) -> ssl.SSLContext | None:
    """The TLS of the link's `role` end ("gateway" or "vehicle"), None for plain TCP
    ([vehicle] tls false): TLS 1.3 only, `role`.pem/.key presented, only ca.pem of
    [vehicle] pki trusted, the peer's certificate required (`link_wrap` checks its name)."""
    if not vehicle.tls:
        return None
    d = Path(vehicle.pki)
    ca, cert, key = d / f"{CA_NAME}.pem", d / f"{role}.pem", d / f"{role}.key"
    ctx = ssl.SSLContext(ssl.PROTOCOL_TLS_SERVER if role == "vehicle"
                         else ssl.PROTOCOL_TLS_CLIENT)
    ctx.minimum_version = ssl.TLSVersion.TLSv1_3
    ctx.check_hostname = False    # the peer is its role (certificate name), not an address
    ctx.verify_mode = ssl.CERT_REQUIRED
    ctx.sslsocket_class = _LinkSocket
    try:
        ctx.load_verify_locations(ca)
        ctx.load_cert_chain(cert, key)
    except (OSError, ssl.SSLError) as e:
        raise ConfigError(f"[vehicle] pki: the {role} needs {ca}, {cert} and {key} "
                          f"(`python -m common.security pki DIR`): {e}") from None
    return ctx


def link_wrap(ctx: ssl.SSLContext, sock: socket.socket, role: str) -> ssl.SSLSocket:
    """TLS on a connected socket (its timeout bounds the handshake): the peer must present
    a certificate of the CA named for the other end's role. Raises ssl.SSLError (the socket
    closed) naming what was wrong."""
    s = ctx.wrap_socket(sock, server_side=role == "vehicle")
    name = dict(rdn[0] for rdn in s.getpeercert().get("subject", ())).get("commonName")
    if name != LINK_PEER[role]:
        s.close()
        raise ssl.SSLError(f"peer certificate is {name!r}, not {LINK_PEER[role]!r}")
    return s


# -- a PKI for one vehicle (openssl) ----------------------------------------------------
def _openssl(*args: str) -> None:
    exe = shutil.which("openssl")
    if exe is None:
        raise SecurityError("openssl not found: install it (apt-get install openssl)")
    r = subprocess.run([exe, *args], capture_output=True, text=True)
    if r.returncode != 0:
        raise SecurityError(f"openssl {args[0]} failed: {r.stderr.strip()}")


def _new_key(path: Path) -> None:
    """A P-256 private key, mode 600."""
    _openssl("genpkey", "-algorithm", "EC", "-pkeyopt", "ec_paramgen_curve:P-256",
             "-out", str(path))
    os.chmod(path, 0o600)


def make_pki(out: str | Path, roles: list[str] | None = None, *, days: int = 3650,
             sans: dict[str, list[str]] | None = None, ca_dir: str | Path | None = None,
             force: bool = False) -> list[Path]:
    """A CA (reused if `ca_dir`/ca.key exists) and, for each role, `<role>.pem` (CN=role,
    SAN 127.0.0.1 and localhost plus `sans[role]`, e.g. the router's shore address) and
    `<role>.key` (P-256, mode 600), signed by it; by default every role of the ACL and
    of the vehicle link. Returns the files written."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    cad = Path(ca_dir) if ca_dir else out / "ca-private"
    cad.mkdir(parents=True, exist_ok=True)
    os.chmod(cad, 0o700)
    ca_key, ca_pem = cad / "ca.key", out / f"{CA_NAME}.pem"
    written: list[Path] = []
    if not ca_key.exists():
        _new_key(ca_key)
        written.append(ca_key)
    if written or not ca_pem.exists():
        _openssl("req", "-x509", "-new", "-key", str(ca_key), "-sha256", "-days", str(days),
                 "-subj", "/CN=isobath-ca", "-addext", "basicConstraints=critical,CA:TRUE",
                 "-addext", "keyUsage=critical,keyCertSign,cRLSign", "-out", str(ca_pem))
        written.append(ca_pem)
    for role in roles or PKI_ROLES:
        if not role or any(c in role for c in "/\\ ,=\"'"):
            raise SecurityError(f"bad role name {role!r}")
        key, pem = out / f"{role}.key", out / f"{role}.pem"
        if pem.exists() and not force:
            continue
        csr, ext = out / f"{role}.csr", out / f"{role}.ext"
        alt = ["IP:127.0.0.1", "DNS:localhost", *((sans or {}).get(role, []))]
        ext.write_text("basicConstraints=CA:FALSE\nkeyUsage=critical,digitalSignature\n"
                       "extendedKeyUsage=serverAuth,clientAuth\n"
                       f"subjectAltName={','.join(alt)}\n")
        try:
            _new_key(key)
            _openssl("req", "-new", "-key", str(key), "-subj", f"/CN={role}", "-out", str(csr))
            _openssl("x509", "-req", "-in", str(csr), "-CA", str(ca_pem), "-CAkey", str(ca_key),
                     "-CAcreateserial", "-days", str(days), "-sha256", "-extfile", str(ext),
                     "-out", str(pem))
        finally:
            csr.unlink(missing_ok=True)
            ext.unlink(missing_ok=True)
        written += [key, pem]
    (out / "ca.srl").unlink(missing_ok=True)
    return written


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m common.security",
                                description=__doc__.splitlines()[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="see docs/security.md")
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("config", help="print configs/zenoh/field.json5 (generated from ROLES)")
    c.add_argument("--out", help="write to this file instead of stdout")
    k = sub.add_parser("pki", help="make a CA and a certificate + key per role (openssl)")
    k.add_argument("dir", help="output directory (ca.pem, <role>.pem, <role>.key)")
    k.add_argument("--roles", default=",".join(PKI_ROLES),
                   help="comma-separated roles (default: every role of the ACL, and "
                        "vehicle for the vehicle link)")
    k.add_argument("--router-san", action="append", default=[],
                   help="extra subjectAltName of the router's certificate, the address "
                        "shore connects to, e.g. IP:192.168.1.20 or DNS:auv690.local "
                        "(repeatable)")
    k.add_argument("--days", type=int, default=3650, help="validity (default 3650)")
    k.add_argument("--ca-dir", help="where the CA's private key is (default DIR/ca-private; "
                                    "move it off the board after issuing)")
    k.add_argument("--force", action="store_true", help="reissue existing certificates")
    args = p.parse_args(argv)
    try:
        if args.cmd == "config":
            text = render_field_config()
            if args.out:
                Path(args.out).write_text(text)
            else:
                sys.stdout.write(text)
        else:
            files = make_pki(args.dir, [r for r in args.roles.split(",") if r],
                             days=args.days, sans={"router": args.router_san},
                             ca_dir=args.ca_dir, force=args.force)
            for f in files:
                print(f)
    except SecurityError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
