"""R1/R2, R6, R8 in the CI profile (the full profile runs the same scenarios via
``bench/reliability.py``, every job to its end): nothing accepted is lost, each killed job runs
again quickly, exactly one result set is committed per job. After a restart, the CI profile
lets a few queued jobs run and cancels the rest."""

from __future__ import annotations

from tests.reliability.chaos import SAMPLED, kill_storm, redis_restart, serve_restart


def test_r1_r2_fifty_jobs_five_kills(settings, redis_client):
    got = kill_storm(settings, redis_client, n_jobs=50, kills=5)
    assert got["kills"] == 5
    assert got["succeeded"] == got["jobs"] == 50, got
    assert got["one_result_set"] == 50 and got["temp_files"] == 0, got
    assert got["executions"] >= 50 + 5 - 1, got  # a kill may land just as a job commits
    assert all(t <= 10 for t in got["rerun_horse_s"]), got  # R1
    assert all(t <= 20 for t in got["rerun_worker_s"]), got  # R2 (CI profile)
    print(
        f"R1/R2: 50/50 succeeded in {got['seconds']:.0f} s, {got['executions']} executions, "
        f"one result set each; re-run after a horse kill "
        f"{max(got['rerun_horse_s']):.1f} s, after a worker kill "
        f"{max(got['rerun_worker_s']):.1f} s (worst)"
    )


def test_r6_redis_sigkill_and_restart(settings, tmp_path):
    got = redis_restart(settings, tmp_path, n_queued=100, n_running=2, finish=False)
    assert got["survived"] == 100, got
    assert got["in_queue_after_restart"] >= 100 - 2, got  # workers may have taken two again
    assert got["resumed_after_s"] <= 10, got
    assert got["succeeded"] + got["canceled"] == 102 and got["succeeded"] >= 2 + SAMPLED, got
    print(
        f"R6: Redis SIGKILLed with 100 queued and 2 running: {got['survived']}/100 survived, "
        f"workers resumed {got['resumed_after_s']:.1f} s after the restart, the running ones "
        f"succeeded (attempts {got['running_attempts']}), {got['succeeded'] - 2} queued ones "
        "run before the rest was canceled"
    )


def test_r8_serve_restart_on_embedded_redis(tmp_path):
    got = serve_restart(tmp_path, n_queued=100, n_running=2, finish=False)
    assert got["survived"] == 100, got
    assert got["resumed_after_s"] <= 10, got
    assert got["succeeded"] + got["canceled"] == 102 and got["succeeded"] >= SAMPLED, got
    assert not got["orphan_redis"], got
    print(
        f"R8: meshgen serve and its embedded Redis SIGKILLed with 100 queued and 2 running: "
        f"{got['survived']}/100 survived, the API answered {got['restart_s']:.1f} s and the "
        f"workers resumed {got['resumed_after_s']:.1f} s after the restart of meshgen serve, "
        "no orphaned redis-server after Ctrl-C"
    )
