"""A lossy link costs a bounded factor: the three daemons' cores on a virtual clock.

``ris_testbed.netsim`` joins the UE, controller and emulator endpoint cores (with the logic their
daemons put around them) by a seeded faulty network, so the time a scan takes is the protocol's
own, deterministic for a seed and free of the machine's speed. Under 30 % loss each way, 5 %
duplication, 5 % reordering and 0-5 ms jitter on every link, a 48-position scan must end with the
lossless run's rows in at most 5x the time of the same links with the jitter alone (issue 15; the
figure over real UDP is in docs/reliability.md).
"""

from __future__ import annotations

import functools

import pytest

from channel_emulator.core import EmulatorCore
from ris_controller.core import build_controller
from ris_core.config import load_config
from ris_core.model.scan import scan_positions
from ris_core.model.signal_model import SignalModel, layout_from_config
from ris_testbed.chaos import FaultSpec
from ris_testbed.netsim import run_virtual_scan
from ris_testbed.simulate import make_sounder, run_closed_loop
from ue_agent.core import UeCore

JITTER = FaultSpec(jitter_s=0.005)
LOSSY = FaultSpec(loss=0.3, duplicate=0.05, reorder=0.05, jitter_s=0.005)
THRESHOLD = -60.0


def scenario() -> dict:
    cfg = load_config(None)
    cfg["scan"]["points"] = [6, 8]  # 48 positions, about a third of them adapt at -60 dBm
    return cfg


@functools.cache
def lossless_rows():
    """The in-process simulator's rows of ``scenario()``: the same for every seed of the network."""
    return simulated(scenario())


def simulated(cfg):
    layout = layout_from_config(cfg)
    model = SignalModel.from_config(cfg, layout=layout)
    positions = scan_positions(cfg)
    trials, records = [], []
    run_closed_loop(build_controller(cfg, layout), UeCore(positions, THRESHOLD, cfg["scan"]["repeats"]),
                    EmulatorCore(model, make_sounder(cfg, model)), model.element_phasors(positions),
                    on_trial=trials.append, on_position=records.append)
    return trials, records


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_a_lossy_scan_ends_with_the_lossless_rows_in_at_most_5x_the_jitter_only_time(seed):
    cfg = scenario()
    clean = run_virtual_scan(cfg, THRESHOLD, faults=JITTER, seed=seed)
    lossy = run_virtual_scan(cfg, THRESHOLD, faults=LOSSY, seed=seed)
    trials, records = lossless_rows()
    # the same rows as the in-process simulator, whatever the network did
    assert len(records) == 48 and len(trials) > 200
    assert clean.positions == records and clean.trials == trials
    assert lossy.positions == records and lossy.trials == trials
    # the faults really happened, and were absorbed by the transactions and reply caches
    ue, ctl = lossy.counters["UE"], lossy.counters["CONTROLLER"]
    assert ue["retransmissions"] > 500 and ctl["retransmissions"] > 200
    assert lossy.counters["EMULATOR"]["duplicates"] > 200 and ctl["duplicates"] > 100
    assert sum(c["timeouts"] for c in lossy.counters.values()) == 0
    ratio = lossy.time_s / clean.time_s
    assert ratio <= 5.0, f"30 % loss cost {ratio:.2f}x the jitter-only link (seed {seed})"


def test_the_bound_holds_with_authentication_too():
    cfg = scenario()
    key = bytes(range(32))
    clean = run_virtual_scan(cfg, THRESHOLD, faults=JITTER, seed=4, key=key)
    lossy = run_virtual_scan(cfg, THRESHOLD, faults=LOSSY, seed=4, key=key)
    assert lossy.positions == clean.positions and lossy.trials == clean.trials
    # a duplicated datagram is refused by the replay window, not served twice
    assert sum(c["replayed"] for c in lossy.counters.values()) > 50
    assert lossy.time_s / clean.time_s <= 5.0


def test_the_old_retransmission_ladder_would_not_meet_the_bound():
    """What the bound guards against: doubling from the first try, to 1 s (the old endpoint)."""
    from ris_core.net.transaction import RetransmissionPolicy

    cfg = scenario()
    old = RetransmissionPolicy(initial_rto_s=0.05, min_rto_s=0.05, max_rto_s=1.0, steady_tries=1, backoff_cap=20.0)
    clean = run_virtual_scan(cfg, THRESHOLD, faults=JITTER, seed=1, policy=old)
    lossy = run_virtual_scan(cfg, THRESHOLD, faults=LOSSY, seed=1, policy=old)
    assert lossy.positions == clean.positions
    assert lossy.time_s / clean.time_s > 5.0
