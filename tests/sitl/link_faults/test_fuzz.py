"""Fuzzing: random and mutated MAVLink frames at the emulator, at the companion's Link and
at Companion.tick in flight; random and mutated YAML configs through every config loader.

Valid-CRC frames with random payloads reach the decoders and handlers with arbitrary field values
(NaN, infinities, huge integers, garbage strings); broken-CRC and mutated frames exercise the
framing. Nothing may raise, hang or leave a side unable to talk; a bad config is a one-line
ConfigError. `rov-bench faults --fuzz N` runs the same targets for longer.
"""

import copy
import math
import random
import select
import shutil
import socket

import numpy as np
import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion.config import ConfigError, config_dir
from companion.control.controller import load_controller_config
from companion.vehicle.link import Link
from companion.model import load_vehicle
from companion.service.settings import load_companion_config
from companion.safety.causes import Cause
from companion.safety.supervisor import Mode
from companion.vehicle.ardusub import GUIDED
from sitl.link_faults.proxy import DOWN, INTERESTING_IDS, build_frame, mutate_frame, proxied_flight
from sitl.emulator.server import mavlink2
from sitl.harness.clients import MavClient, running_emulator

# reproducible in CI (derandomize); `rov-bench faults --fuzz N` explores with fresh randomness
FAST = settings(deadline=None, suppress_health_check=list(HealthCheck), database=None,
                derandomize=True)
IDS = sorted(mavlink2.mavlink_map)


@st.composite
def mavlink_bytes(draw, sysids=(1, 255, 250, 0, 77), ids=INTERESTING_IDS):
    """Random bytes, valid-CRC frames of random payload, broken-CRC frames, mutations of them."""
    kind = draw(st.sampled_from(["raw", "valid", "badcrc", "mutated", "mutated_crc", "v1"]))
    if kind == "raw":
        return draw(st.binary(min_size=1, max_size=300))
    msg_id = draw(st.one_of(st.sampled_from(ids), st.sampled_from(IDS)))
    size = mavlink2.mavlink_map[msg_id].unpacker.size
    payload = draw(st.one_of(st.binary(min_size=size, max_size=size), st.binary(max_size=255)))
    sysid = draw(st.sampled_from(sysids))
    compid = draw(st.sampled_from([1, 190, 191, 0]))
    frame = build_frame(msg_id, payload, sysid=sysid, compid=compid, seq=draw(st.integers(0, 255)),
                        crc_ok=kind != "badcrc", v1=kind == "v1" and msg_id < 256)
    if kind.startswith("mutated"):
        frame = mutate_frame(frame, random.Random(draw(st.integers(0, 2**32))),
                             keep_crc=kind == "mutated_crc")
    return frame


# -- the emulator ------------------------------------------------------------------------------------
@pytest.mark.integration
def test_emulator_survives_fuzzed_frames():
    with running_emulator(lockstep=True, params={"FS_PILOT_INPUT": 0}) as emu:
        fuzzer = MavClient(emu.ports[0], source_system=255, heartbeat=False)
        count = [0]

        @settings(FAST, max_examples=300)
        @given(st.lists(mavlink_bytes(), min_size=1, max_size=4))
        def feed(chunks):
            for c in chunks:
                fuzzer.conn.write(c)
            count[0] += len(chunks)
            emu.advance(0.0025)                    # one physics step: the input is read first
            assert emu.error is None and emu.running

        try:
            feed()
        finally:
            fuzzer.close()
        assert count[0] >= 300
        snap = emu.snapshot()
        assert np.all(np.isfinite(snap.x)) and np.all(np.isfinite(snap.tau))
        assert set(snap.thruster_pwm.tolist()) <= {0.0} | set(range(1100, 1901))
        with MavClient(emu.ports[0], source_system=250) as gcs:   # still a working vehicle
            assert gcs.get_param("FRAME_CONFIG") == 2


# -- the companion's Link ------------------------------------------------------------------------
@pytest.fixture
def fake_vehicle():
    srv = socket.socket()
    srv.bind(("127.0.0.1", 0))
    srv.listen(1)
    link = Link(f"tcp:127.0.0.1:{srv.getsockname()[1]}")
    link.open()
    peer, _ = srv.accept()
    try:
        yield link, peer
    finally:
        link.close()
        peer.close()
        srv.close()


def _drain(link, timeout=0.2):
    """Poll while the link's socket has data (bounded)."""
    sock = link.conn.port
    got = []
    while select.select([sock], [], [], timeout)[0]:
        got += link.poll()
        timeout = 0.0
        if link.conn is None:
            break
    return got


@pytest.mark.integration
def test_link_survives_fuzzed_bytes(fake_vehicle):
    link, peer = fake_vehicle
    count = [0]

    @settings(FAST, max_examples=300)
    @given(st.lists(mavlink_bytes(), min_size=1, max_size=6))
    def feed(chunks):
        peer.sendall(b"".join(chunks))
        count[0] += len(chunks)
        for m in _drain(link, 0.05):
            assert m.get_srcSystem() == 1 and m.get_srcComponent() == 1   # only the vehicle
        assert link.is_open

    feed()
    assert count[0] >= 300 and link.bad_frames > 0 and link.foreign > 0
    # it still hears the vehicle (zeros end whatever partial frame the parser was in)
    hb = bytes(mavlink2.MAVLink_heartbeat_message(12, 3, 209, 4, 4, 3).pack(
        mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)))
    link.vehicle_heartbeat = None
    for _ in range(5):
        peer.sendall(bytes(300) + hb)
        _drain(link)
        if link.vehicle_heartbeat is not None:
            break
    assert link.vehicle_heartbeat is not None and link.vehicle_heartbeat.base_mode == 209


# -- Companion.tick in flight ------------------------------------------------------------------------
@pytest.mark.integration
def test_companion_tick_survives_fuzz_in_flight():
    with proxied_flight() as f:
        f.run_until(lambda r: r.mode is Mode.STANDBY, 5.0)
        f.gcs.arm()
        f.gcs.set_mode(GUIDED)
        f.run_until(lambda r: r.mode is Mode.ACTIVE and f.companion.output.ready, 3.0)
        modes = []
        # vehicle telemetry with random content (a random HEARTBEAT would just disarm it: the
        # vehicle is trusted without signing, see test_signing.py)
        telemetry = (1, 22, 30, 32, 36, 65, 74, 77, 253)

        @settings(FAST, max_examples=60)
        @given(st.lists(mavlink_bytes(sysids=(1, 1, 1, 2, 255), ids=telemetry), min_size=1, max_size=3))
        def inject(chunks):
            f.proxy.inject(DOWN, b"".join(chunks))
            rep = f.step()
            modes.append(rep.mode)
            if rep.pwm is not None:
                assert np.all(np.isfinite(rep.pwm)) and np.all((rep.pwm >= 1100) & (rep.pwm <= 1900))
                if rep.mode is not Mode.ACTIVE:
                    assert np.all(rep.pwm == 1500)

        inject()
        # frames forging the vehicle's own system and component (1/1, random sequence numbers)
        # are a second vehicle to the identity watch (companion/safety/identity.py), which
        # releases on them by design; how many land inside its 2 s window depends on how they
        # interleave with the vehicle's own frames (the CI machine's timing). So: either the fuzz
        # ran in control throughout, or the companion left control for that reason alone.
        active = modes.count(Mode.ACTIVE)
        cause = f.companion.supervisor.release_kind
        assert active >= 30 or (cause is Cause.VEHICLE_IDENTITY and active >= 5), (active, cause)
        f.step(10)
        thr = np.array(f.thruster_pwm)
        assert np.all((thr == 0) | ((thr >= 1100) & (thr <= 1900)))
        assert f.companion.link.bad_frames + f.companion.link.foreign > 0


# -- configs -------------------------------------------------------------------------------------------
scalars = st.one_of(st.none(), st.booleans(), st.integers(-10**20, 10**20),
                    st.floats(allow_nan=True, allow_infinity=True), st.text(max_size=20),
                    st.sampled_from(["tcp:127.0.0.1:5760", "GUIDED", "sine", "passthrough", "1e400",
                                     ".nan", "vehicle/bluerov2_heavy.yaml", "tracking"]))
values = st.recursive(scalars, lambda kids: st.one_of(
    st.lists(kids, max_size=8), st.dictionaries(st.one_of(st.text(max_size=12), st.integers()),
                                                kids, max_size=6)), max_leaves=30)

LOADERS = {
    "companion": (config_dir() / "companion.yaml", lambda p: load_companion_config(p)),
    "vehicle": (config_dir() / "vehicle" / "bluerov2_heavy.yaml", lambda p: load_vehicle(p)),
    "controller": (config_dir() / "controller.yaml", lambda p: load_controller_config(p, "tracking")),
}


def _paths(node, prefix=()):
    yield prefix
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _paths(v, prefix + (i,))


def _check(loader, path):
    try:
        loader(path)
    except ConfigError as exc:
        msg = str(exc)
        assert msg and "\n" not in msg and "Traceback" not in msg


@pytest.mark.integration
@pytest.mark.parametrize("which", sorted(LOADERS))
def test_mutated_configs_give_config_errors_only(which, tmp_path):
    src, loader = LOADERS[which]
    base = yaml.safe_load(src.read_text())
    paths = list(_paths(base))[1:]
    # beside a copy of the config folder: the files it names (relative to it) are found, so
    # the checks after them are fuzzed too
    shutil.copytree(config_dir(), tmp_path / "config")
    out = tmp_path / "config" / src.relative_to(config_dir()).parent / "c.yaml"

    @settings(FAST, max_examples=80)
    @given(st.sampled_from(paths), values, st.sampled_from(["replace", "delete", "add"]))
    def mutate(path, value, how):
        data = copy.deepcopy(base)
        node = data
        for k in path[:-1]:
            node = node[k]
        if how == "replace" or isinstance(node, list):
            node[path[-1]] = value
        elif how == "delete":
            del node[path[-1]]
        else:
            node[f"{path[-1]}_x"] = value
        out.write_text(yaml.safe_dump(data, allow_unicode=True))
        _check(loader, out)

    mutate()


@pytest.mark.integration
@pytest.mark.parametrize("which", sorted(LOADERS))
def test_random_yaml_gives_config_errors_only(which, tmp_path):
    _, loader = LOADERS[which]
    out = tmp_path / "c.yaml"

    @settings(FAST, max_examples=60)
    @given(st.one_of(values.map(lambda v: yaml.safe_dump(v, allow_unicode=True)),
                     st.text(max_size=200)))
    def load(text):
        out.write_text(text, encoding="utf-8")
        _check(loader, out)

    load()


def test_non_utf8_and_unsafe_yaml_are_config_errors(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_bytes(b"\xff\xfe\x00bad")
    with pytest.raises(ConfigError):
        load_companion_config(p)
    p.write_text("vehicle: !!python/object/apply:os.system ['true']\n")
    with pytest.raises(ConfigError, match="invalid YAML"):
        load_companion_config(p)
    assert math.isfinite(load_vehicle(config_dir() / "vehicle" / "bluerov2_heavy.yaml").m)
