"""`salat bench service` runs end to end (the figures themselves are not tested)."""

import numpy as np

from salat_service.cli.bench_service import PHASES, format_table, run_service_bench


def test_service_bench_measures_every_case() -> None:
    rows, phases, notes = run_service_bench(n=20, n_ik=3, clients=2, seconds=0.3, rounds=2)
    assert [(r.case.split(" ")[0], "verified" in r.case, r.path) for r in rows] == [
        ("docker", False, "in-process"),
        ("docker", True, "in-process"),
        ("profile_transfer", False, "in-process"),
        ("docker", False, "zenoh, 1 client"),
        ("docker", True, "zenoh, 1 client"),
        ("profile_transfer", False, "zenoh, 1 client"),
        ("raw", False, "zenoh, 1 client, median of 2 rounds"),
        ("docker", False, "zenoh, 1 client, median of 2 rounds"),
        ("docker", False, "zenoh, 1 client, median of 2 rounds"),
        ("docker", False, "zenoh, 2 clients"),
    ]
    echo, bytes_only, served = rows[6], rows[7], rows[8]
    assert "bytes only" in bytes_only.case and len(bytes_only.rounds) == 2
    assert len(echo.rounds) == len(served.rounds) == 2
    assert echo.p50_ms == np.median(echo.rounds) and served.p50_ms == np.median(served.rounds)
    for r in rows:
        assert r.p50_ms <= r.p99_ms and r.rate > 0  # for verified: some answers passed
        # A verified search that finds nothing is an answer of the service, not a failure.
        assert set(r.errors) <= ({"no_valid_trajectory"} if "verified" in r.case else set())
    echo_phases, served_phases = phases
    assert echo_phases.path == echo.case and served_phases.path.startswith("docker (T=30")
    assert set(echo_phases.p50_us) == set(PHASES) - {"compute"}
    assert set(served_phases.p50_us) == set(PHASES)
    for p in phases:  # every phase took time, and the whole is no less than its slowest
        assert all(v > 0 for v in p.p50_us.values())
        assert p.p50_us["whole"] >= p.p50_us["wait"]
    # The server's compute is part of its wait, and what the wait has beyond it is positive.
    assert served_phases.p50_us["compute"] < served_phases.p50_us["wait"]
    assert 0 < served_phases.beyond_us < served_phases.p50_us["wait"]
    assert echo_phases.beyond_us == echo_phases.p50_us["wait"]
    table = format_table(rows, notes, phases)
    assert table.count("\n| ") == 11 + 2 + 2 and "Zenoh adds" in table and "tpgmm trained" in table
    assert "Where a round trip goes" in table and "the client's own steps take" in table
    above = f"{served.p50_ms - echo.p50_ms:.3f} ms above the raw echo at the p50"
    assert f"Through the server, {served.case} is {above}" in table
