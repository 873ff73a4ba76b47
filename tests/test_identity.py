"""agent/identity.py, agent/estop.py, agent/acl.py and the decoder's trust checks (agent/messages.py):
keys and roster files, signed envelopes bound to their key expression, session epochs, the
jump check bounded by elapsed time, the e-stop latch (stop from anyone, fresh operator
releases only), the ACL rules."""
from __future__ import annotations

import stat
import subprocess
import sys
from pathlib import Path

import msgpack
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from agent.errors import InputError
from agent.estop import EstopLatch, latch_reply, parse_latch_reply
from agent.identity import (
    SigningIdentity, Trust, TrustConfig, load_key, load_roster, load_trust, make_fleet, seal, signed_bytes,
)
from agent.messages import EstopMessage, StateDecoder, StateMessage, TruthMessage, decode_truth, encode_estop, encode_state, encode_truth
from agent.transport.keys import beacon_key, estop_key, state_key, truth_key

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture()
def fleet(tmp_path):
    made = make_fleet(tmp_path / "keys", ["r1", "r2"], ["operator"])
    roster = load_roster(made.roster)
    keys = {name: load_key(made.key(name)) for name in ("r1", "r2", "operator")}
    return made, roster, keys


def state(robot="r1", seq=0, t=0.0, pos=(0.0, 0.0), epoch=1, tick=None) -> bytes:
    return encode_state(StateMessage(id=robot, epoch=epoch, seq=seq, tick=seq if tick is None else tick, t=t,
                                     pos=pos, heading=0.0, vel=(0.0, 0.0)))


# ----------------------------------------------------------------------------- files


def test_key_files_are_private_and_the_roster_lists_every_public_key(fleet):
    made, roster, keys = fleet
    for name, path in made.keys.items():
        assert stat.S_IMODE(path.stat().st_mode) == 0o600, path
        assert path.name == f"{name}.key"
    assert set(roster.robots) == {"r1", "r2"} and set(roster.operators) == {"operator"}
    assert bytes(roster.robots["r1"]) == bytes(keys["r1"].public_key)
    assert keys["operator"].role == "operator" and keys["r2"].role == "robot"


def test_make_fleet_keeps_existing_keys_and_adds_robots(fleet, tmp_path):
    made, roster, keys = fleet
    again = make_fleet(made.directory, ["r1", "r2", "r3.a"], ["operator"])
    grown = load_roster(again.roster)
    assert bytes(grown.robots["r1"]) == bytes(roster.robots["r1"])  # kept
    assert set(grown.robots) == {"r1", "r2", "r3.a"}  # a dotted id, quoted in the TOML
    remade = load_roster(make_fleet(made.directory, ["r1"], ["operator"], keep=False).roster)
    assert bytes(remade.robots["r1"]) != bytes(roster.robots["r1"])


@pytest.mark.parametrize("text, needle", [
    ('id = "r1"\nrole = "robot"\nprivate_key = "rsa:abc"\n', "private_key: not a key"),
    ('id = "r1"\nrole = "robot"\nprivate_key = "ed25519:AAAA"\n', "32 bytes"),
    ('id = "r1"\nrole = "pilot"\nprivate_key = "ed25519:AAAA"\n', "role"),
    ('id = "r1"\nrole = "robot"\n', "private_key"),
    ("not toml [", "not a valid TOML"),
])
def test_a_broken_key_file_is_one_clear_error_naming_the_file(tmp_path, text, needle):
    path = tmp_path / "bad.key"
    path.write_text(text)
    with pytest.raises(InputError) as error:
        load_key(path)
    assert str(error.value).startswith(str(path)) and needle in str(error.value), str(error.value)


def test_a_broken_roster_names_the_entry(tmp_path):
    path = tmp_path / "roster.toml"
    path.write_text('version = 1\n[robots]\nr1 = "ed25519:!!"\n')
    with pytest.raises(InputError, match=r"robots\.r1: not valid base64"):
        load_roster(path)
    path.write_text('version = 2\n')
    with pytest.raises(InputError, match="version"):
        load_roster(path)
    with pytest.raises(InputError, match="no such roster"):
        load_roster(tmp_path / "missing.toml")


def test_trust_is_secure_by_default_and_checks_whose_key_it_is(fleet):
    made, _, _ = fleet
    with pytest.raises(InputError, match="no key and roster"):
        load_trust(TrustConfig(), "r1")
    with pytest.raises(InputError, match="the key of 'r2', not of 'r1'"):
        load_trust(TrustConfig(key=made.key("r2"), roster=made.roster), "r1")
    with pytest.raises(InputError, match="insecure = true with a key"):
        load_trust(TrustConfig(key=made.key("r1"), insecure=True), "r1")
    other = make_fleet(made.directory.parent / "other", ["r1"], ["operator"])
    with pytest.raises(InputError, match="not the roster's entry robots.r1"):
        load_trust(TrustConfig(key=other.key("r1"), roster=made.roster), "r1")
    trust = load_trust(TrustConfig(key=made.key("r1"), roster=made.roster), "r1")
    assert trust.secure and trust.identity.id == "r1"
    assert not load_trust(TrustConfig(insecure=True), "r1").secure
    operator = load_trust(TrustConfig(key=made.key("operator"), roster=made.roster), None, role="operator")
    assert operator.identity.role == "operator"


# ----------------------------------------------------------------------------- envelopes


def test_a_signature_binds_the_key_expression_and_the_body(fleet):
    _, roster, keys = fleet
    trust = Trust(None, roster)
    key = state_key("s", "r1")
    sealed = seal(keys["r1"], "r1", key, state())
    assert trust.open(key, sealed, robot="r1").verified
    assert trust.open(state_key("t", "r1"), sealed, robot="r1") == "bad_signature"  # replayed in another swarm
    assert trust.open(truth_key("s", "r1"), sealed, robot="r1") == "bad_signature"  # on another topic
    signer, body, signature = msgpack.unpackb(sealed)
    altered = msgpack.packb([signer, state(seq=2**63 - 1), signature])
    assert trust.open(key, altered, robot="r1") == "bad_signature"  # the body changed
    assert keys["r1"].signing_key.verify_key.verify(signed_bytes(key, body), signature)


def test_a_pair_mac_is_made_and_checked_by_its_two_robots_only(tmp_path):
    made = make_fleet(tmp_path / "keys", ["r1", "r2", "r3"], ["operator"])
    roster = load_roster(made.roster)
    trusts = {name: Trust(load_key(made.key(name)), roster) for name in ("r1", "r2", "r3")}
    assert trusts["r1"].pair_key("r2") == trusts["r2"].pair_key("r1")  # both ends derive the same
    assert len({trusts["r1"].pair_key("r2"), trusts["r1"].pair_key("r3"), trusts["r2"].pair_key("r3")}) == 3
    assert trusts["r1"].pair_key("ghost") is None and trusts["r1"].pair_key("r1") is None
    assert Trust(None, roster).pair_key("r1") is None and Trust.insecure().pair_key("r1") is None
    key = state_key("s", "r1")
    for_r2 = trusts["r1"].seal_for("r2", key, state())
    assert len(msgpack.unpackb(for_r2)[2]) == 16
    opened = trusts["r2"].open(key, for_r2, robot="r1", pair_mac=True)
    assert opened.verified and opened.body == state()
    # not on a Zenoh key (no pair_mac), not for a third robot, not on another key, not altered
    assert trusts["r2"].open(key, for_r2, robot="r1") == "bad_signature"
    assert trusts["r3"].open(key, for_r2, robot="r1", pair_mac=True) == "bad_signature"
    assert trusts["r2"].open(state_key("t", "r1"), for_r2, robot="r1", pair_mac=True) == "bad_signature"
    signer, body, mac = msgpack.unpackb(for_r2)
    altered = msgpack.packb([signer, state(seq=5), mac])
    assert trusts["r2"].open(key, altered, robot="r1", pair_mac=True) == "bad_signature"
    # r3 holds its own pair key with r2, not r1's: it cannot speak as r1 to r2
    forged = msgpack.packb(["r1", state(), trusts["r3"].seal_for("r2", key, state())[-16:]])
    assert trusts["r2"].open(key, forged, robot="r1", pair_mac=True) == "bad_signature"
    # an operator's message is never taken on a pair MAC
    operator_trust = Trust(load_key(made.key("operator")), roster)
    assert operator_trust.seal_for("r2", estop_key("s"), b"x") is None
    stop_with_mac = msgpack.packb(["operator", b"x", for_r2[-16:]])
    assert trusts["r2"].open(estop_key("s"), stop_with_mac, operator=True, pair_mac=True) == "bad_signature"
    decoder = StateDecoder(trust=trusts["r2"])
    assert decoder.decode("r1", for_r2, key, pair_mac=True) is not None and decoder.accepted == 1


@settings(max_examples=40, deadline=None)
@given(body=st.binary(max_size=1500), key_robot=st.sampled_from(["r1", "r2"]), swarm=st.sampled_from(["s", "swarm-9"]))
def test_a_pair_sealer_seals_as_seal_for_does(pair_fleet, body: bytes, key_robot: str, swarm: str):
    trusts = pair_fleet
    key = state_key(swarm, key_robot)
    for sender, receivers in (("r1", ["r2", "r3", "ghost", "r1"]), ("r2", ["r1", "r3"])):
        sealed_for = trusts[sender].pair_sealer(key, body)
        assert [sealed_for(r) for r in receivers] == [trusts[sender].seal_for(r, key, body) for r in receivers]
    assert trusts["operator"].pair_sealer(key, body)("r2") is None  # an operator has no pair keys
    assert Trust.insecure().pair_sealer(key, body)("r2") is None


@pytest.fixture(scope="module")
def pair_fleet(tmp_path_factory):
    made = make_fleet(tmp_path_factory.mktemp("keys"), ["r1", "r2", "r3"], ["operator"])
    roster = load_roster(made.roster)
    return {name: Trust(load_key(made.key(name)), roster) for name in ("r1", "r2", "r3", "operator")}


@pytest.mark.parametrize("make, reason", [
    (lambda keys: state(), "unsigned"),  # a bare map, no envelope
    (lambda keys: seal(None, "r1", state_key("s", "r1"), state()), "unsigned"),
    (lambda keys: seal(keys["r2"], "r2", state_key("s", "r1"), state()), "id_mismatch"),  # r2 signing for r1
    (lambda keys: seal(keys["r2"], "r1", state_key("s", "r1"), state()), "bad_signature"),  # r2's key, claiming r1
    (lambda keys: seal(SigningIdentity.generate("g1", "robot"), "g1", state_key("s", "g1"), state("g1")), "unknown_sender"),
    (lambda keys: b"\xc1", "undecodable"),
    (lambda keys: msgpack.packb(["r1", "body-not-bytes", b""]), "undecodable"),
])
def test_every_forgery_is_refused_with_its_reason(fleet, make, reason):
    _, roster, keys = fleet
    payload = make(keys)
    robot = "g1" if reason == "unknown_sender" else "r1"
    decoder = StateDecoder(trust=Trust(None, roster))
    assert decoder.decode(robot, payload, state_key("s", robot)) is None
    assert decoder.rejections == {reason: 1}


def test_insecure_believes_signed_unsigned_and_bare_states(fleet):
    _, _, keys = fleet
    decoder = StateDecoder()
    assert decoder.decode("r1", state(seq=1), state_key("s", "r1")) is not None
    assert decoder.decode("r1", seal(None, "r1", state_key("s", "r1"), state(seq=2)), state_key("s", "r1")) is not None
    assert decoder.decode("r1", seal(keys["r2"], "r2", "x", state(seq=3))) is not None  # nothing checked


def test_a_beacon_verifies_as_the_state_it_copies_and_a_truth_on_its_own_key(fleet):
    _, roster, keys = fleet
    trust = Trust(None, roster)
    sealed = seal(keys["r1"], "r1", state_key("s", "r1"), state())
    assert trust.open(state_key("s", "r1"), sealed, robot="r1").verified
    assert trust.open(beacon_key("s", "r1"), sealed, robot="r1") == "bad_signature"  # never signed for the beacon key
    truth = TruthMessage(id="r1", t=1.0, pos=(1.0, 2.0), heading=0.0, tick=3)
    signed_truth = seal(keys["r1"], "r1", truth_key("s", "r1"), encode_truth(truth))
    assert decode_truth("r1", signed_truth, trust=trust, key_expr=truth_key("s", "r1")) == (truth, "")
    assert decode_truth("r1", encode_truth(truth), trust=trust, key_expr=truth_key("s", "r1")) == (None, "unsigned")


# ----------------------------------------------------------------------------- epochs and jumps


def test_a_restarted_robot_is_accepted_and_a_forged_seq_cannot_lock_it_out(fleet):
    _, roster, keys = fleet
    key = state_key("s", "r1")
    decoder = StateDecoder(trust=Trust(None, roster))

    def signed(**fields) -> bytes:
        return seal(keys["r1"], "r1", key, state(**fields))

    assert decoder.decode("r1", signed(seq=5, epoch=100), key) is not None
    # The lockout: seq 2**63 - 1, but not signed by r1: refused, so r1's next state still counts.
    forged = msgpack.packb(["r1", state(seq=2**63 - 1, epoch=100), b"\x00" * 64])
    assert decoder.decode("r1", forged, key) is None
    assert decoder.decode("r1", signed(seq=6, epoch=100), key) is not None
    assert decoder.decode("r1", signed(seq=6, epoch=100), key) is None  # the latest again: a repeat
    assert decoder.decode("r1", signed(seq=5, epoch=100), key) is None  # a replay of an older one
    assert decoder.decode("r1", signed(seq=3, epoch=99), key) is None  # an older session
    assert decoder.decode("r1", signed(seq=0, epoch=200), key) is not None  # restarted: seq from 0
    assert decoder.rejections == {"bad_signature": 1, "old_seq": 2} and decoder.repeats == 1


def test_the_jump_check_bounds_motion_by_elapsed_time_not_per_message():
    # 1 m/s plus 0.5 m of slack refilled over 10 s: a forger walking at 5 m/s in small steps
    # (each within one message's slack) is stopped once the slack is spent.
    decoder = StateDecoder(max_speed_mps=1.0, jump_slack_m=0.5, jump_refill_s=10.0)
    assert decoder.decode("r1", state(seq=0, t=0.0, pos=(0.0, 0.0))) is not None
    accepted = []
    for n in range(1, 40):
        t = 0.05 * n
        accepted.append(decoder.decode("r1", state(seq=n, t=t, pos=(5.0 * t, 0.0))) is not None)
    walked = [0.05 * (i + 1) * 5.0 for i, ok in enumerate(accepted) if ok]
    assert max(walked) <= 1.0 * 0.05 * 40 + 0.5 * (1 + 2.0 / 10.0) + 1e-9
    assert decoder.rejections["impossible_jump"] > 20
    # A robot moving at the speed bound is never refused.
    honest = StateDecoder(max_speed_mps=1.0, jump_slack_m=0.5)
    for n in range(200):
        assert honest.decode("r2", state("r2", seq=n, t=0.1 * n, pos=(0.1 * n, 0.0))) is not None


def test_states_too_old_or_from_the_future_are_refused():
    decoder = StateDecoder(clock=lambda: 1000.0, max_clock_lead_s=1.0, max_age_s=30.0)
    assert decoder.decode("r1", state(seq=0, t=1000.5)) is not None
    assert decoder.decode("r1", state(seq=1, t=1002.0)) is None
    assert decoder.decode("r1", state(seq=2, t=960.0)) is None
    assert decoder.rejections == {"future_time": 1, "expired": 1}


# ----------------------------------------------------------------------------- e-stop


def release(keys, t: float, nonce: int = 1, sender: str = "operator", by: str = "operator", reset: bool = True) -> bytes:
    body = encode_estop(EstopMessage(reset=reset, sender=sender, t=t, nonce=nonce))
    return seal(keys[by], by, estop_key("s"), body)


def test_a_stop_from_anyone_latches_only_a_fresh_operator_release_opens(fleet):
    _, roster, keys = fleet
    latch = EstopLatch(Trust(None, roster), max_skew_s=2.0)
    key = estop_key("s")
    assert latch.receive(key, b"garbage", 100.0).kind == "latched"  # a garbled stop still stops
    assert latch.by == "<undecodable>"
    for payload in (msgpack.packb({"v": 1, "reset": True}), msgpack.packb({"v": 2, "reset": True}),
                    seal(None, "operator", key, encode_estop(EstopMessage(reset=True, sender="operator", t=101.0))),
                    release(keys, 101.0, by="r1", sender="r1"),  # a robot's key is not an operator's
                    release(keys, 101.0, sender="someone-else"),  # the operator's key, another name
                    release(keys, 97.0),  # signed before the latch (minus the skew)
                    release(keys, 110.0)):  # from the future
        event = latch.receive(key, payload, 101.0)
        assert event.kind == "rejected" and latch.latched, event
    assert latch.rejected == {"unsigned": 3, "unknown_sender": 1, "id_mismatch": 1, "before_latch": 1,
                              "future_time": 1}
    genuine = release(keys, 101.0, nonce=7)
    event = latch.receive(key, genuine, 101.5)
    assert event.kind == "released" and event.by == "operator" and not latch.latched
    assert latch.receive(key, release(keys, 102.0, reset=False), 102.0).kind == "latched"  # a signed stop
    assert latch.by == "operator"
    event = latch.receive(key, genuine, 103.0)  # the earlier release, replayed
    assert event.kind == "rejected" and event.reason == "replay" and latch.latched
    assert latch.receive(key, release(keys, 103.0, nonce=8), 103.0).kind == "released"


def test_an_insecure_latch_opens_for_any_well_formed_release():
    latch = EstopLatch(Trust.insecure())
    latch.receive(estop_key("s"), encode_estop(EstopMessage()), 1.0)
    assert latch.receive(estop_key("s"), encode_estop(EstopMessage(reset=True, sender="x")), 2.0).kind == "released"


def test_the_latch_survives_a_restart_through_the_latch_query(fleet):
    _, roster, keys = fleet
    running = EstopLatch(Trust(None, roster))
    assert latch_reply(running, "r1") is None  # not latched: no answer
    running.receive(estop_key("s"), encode_estop(EstopMessage(sender="panic")), 500.0)
    since, by = parse_latch_reply(latch_reply(running, "r1"))
    assert since == 500.0 and "r1" in by
    restarted = EstopLatch(Trust(None, roster))
    assert restarted.latch_from_peer(since, by, 530.0).kind == "latched"
    assert restarted.since_s == 500.0  # the operator's release of that latch releases it too
    assert restarted.receive(estop_key("s"), release(keys, 531.0), 531.0).kind == "released"
    assert parse_latch_reply(b"\xc1") is None and parse_latch_reply(msgpack.packb({"latched": False})) is None


def test_a_latch_reply_that_crossed_the_operators_release_does_not_latch_a_starting_node(fleet):
    _, roster, keys = fleet
    starting = EstopLatch(Trust(None, roster))  # max_skew_s 2 s
    assert starting.receive(estop_key("s"), release(keys, 531.0), 531.0).kind == "repeat"  # nothing latched yet
    # A peer the release has not reached answers the query: latched since 500 s, released at 531 s.
    event = starting.latch_from_peer(500.0, "latched at r1 by panic", 531.5)
    assert (event.kind, event.reason) == ("ignored", "released_since") and not starting.latched
    # A latch within the skew of the release, or after it, still latches.
    assert starting.latch_from_peer(529.5, "latched at r2 by panic", 531.5).kind == "latched"
    later = EstopLatch(Trust(None, roster))
    later.receive(estop_key("s"), release(keys, 531.0), 531.0)
    assert later.latch_from_peer(540.0, "latched at r1 by panic", 541.0).kind == "latched"
    # An unverified release teaches nothing: the reply latches.
    forged = EstopLatch(Trust(None, roster))
    forged.receive(estop_key("s"), encode_estop(EstopMessage(reset=True, sender="operator", t=531.0)), 531.0)
    assert forged.latch_from_peer(500.0, "latched at r1 by panic", 531.5).kind == "latched"


# ----------------------------------------------------------------------------- ACL and CLI


def test_the_acl_lets_each_robot_put_only_its_own_keys():
    from agent.acl import access_control

    acl = access_control(["r1", "r2"], ["alice"], ["monitor"], ["router"])
    rules = {rule["id"]: rule for rule in acl["rules"]}
    policies = {tuple(p["subjects"]): p["rules"] for p in acl["policies"]}
    assert acl["default_permission"] == "deny" and acl["enabled"] is True
    assert rules["robot-r1"]["key_exprs"] == ["tether/*/robot/r1/**"] and rules["robot-r1"]["flows"] == ["ingress"]
    assert "put" in rules["robot-r1"]["messages"] and "put" not in rules["fleet-read"]["messages"]
    assert rules["operator-estop"]["key_exprs"] == ["tether/*/estop"]
    assert "robot-r2" not in policies[("robot-r1",)] and "operator-estop" not in policies[("robot-r1",)]
    assert policies[("monitors",)] == ["fleet-egress", "fleet-read"]  # reads only
    subjects = {s["id"]: s["cert_common_names"] for s in acl["subjects"]}
    assert subjects == {"robot-r1": ["r1"], "robot-r2": ["r2"], "operators": ["alice"], "monitors": ["monitor"],
                        "routers": ["router"]}
    with pytest.raises(ValueError):
        access_control(["r1/*"])


def test_tether_keys_makes_keys_a_roster_and_an_acl(tmp_path):
    def tether(*argv):
        return subprocess.run([sys.executable, "-m", "agent.cli", *argv], capture_output=True, text=True, cwd=ROOT,
                              timeout=60)

    done = tether("keys", "new", str(tmp_path / "k"), "--scenario", "scenarios/paper3.toml", "--operators", "alice")
    assert done.returncode == 0, done.stderr
    roster = load_roster(tmp_path / "k" / "roster.toml")
    assert set(roster.robots) == {"p1", "p2", "p3"} and set(roster.operators) == {"alice"}
    done = tether("keys", "acl", str(tmp_path / "k" / "roster.toml"), "--out", str(tmp_path / "acl.json5"))
    assert done.returncode == 0, done.stderr
    import zenoh

    config = zenoh.Config()
    config.insert_json5("access_control", (tmp_path / "acl.json5").read_text())  # Zenoh takes it
    bad = tether("keys", "new", str(tmp_path / "k2"), "--robots", "bad/id")
    assert bad.returncode == 2 and bad.stderr.count("\n") == 1 and "bad/id" in bad.stderr, bad.stderr
    no_key = tether("agent", "--scenario", "scenarios/paper3.toml", "--id", "p1", "--ticks", "1")
    assert no_key.returncode == 2 and "tether keys new" in no_key.stderr and no_key.stderr.count("\n") == 1
    reset = tether("estop", "--swarm", "s", "--reset", "--wait", "0", "--repeat-for", "0")
    assert reset.returncode == 2 and "--reset needs the operator's --key" in reset.stderr, reset.stderr
    wrong = tether("estop", "--swarm", "s", "--reset", "--key", str(tmp_path / "k" / "p1.key"),
                   "--roster", str(tmp_path / "k" / "roster.toml"), "--wait", "0", "--repeat-for", "0")
    assert wrong.returncode == 2 and "wanted an operator's" in wrong.stderr, wrong.stderr
