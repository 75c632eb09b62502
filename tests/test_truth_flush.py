"""Nothing lost (issue 7): the server flushes its truth as it goes, and ``load_truth`` reads the
flushed chunks of a server that was killed exactly as the final ``truth.npz`` of one that
stopped cleanly. The server runs in this process, not paced, on private loopback ports (no
standard SITL port is touched)."""

from __future__ import annotations

import numpy as np
import pytest
from sitl_helpers import free_port_bases, free_udp_port

from mission.catalog import load_scenario
from sim_bridge.server import TRUTH_KEYS, ServerOptions, SimServer, load_truth
from towline.keys import generate_key


def _server(out, duration_s):
    sc = load_scenario("ch5_three_leaders", ["cables.model=elastic", "cables.lean=outward"])
    b = free_port_bases(3, start=47200)
    opts = ServerOptions(
        key=generate_key(), out_dir=out, duration_s=duration_s, realtime=False, stats_interval_s=0.5,
        payload_stream_dest=("127.0.0.1", free_udp_port()), monitor_dest=("127.0.0.1", free_udp_port()),
        gcs_port=free_udp_port(), offboard_local_base=b["offboard_local_base"],
        offboard_remote_base=b["offboard_remote_base"], offboard_remote_high_base=b["offboard_remote_base_high"],
        gcs_local_base=b["gcs_local_base"],
    )  # fmt: skip
    return SimServer(sc, opts)


def test_truth_chunks_while_running_equal_the_final_truth(tmp_path):
    srv = _server(tmp_path / "sim", 2.0)
    chunks_seen = []
    flush = srv._flush_truth_chunk

    def spy():
        flush()
        chunks_seen.append(srv._truth_flushed)

    srv._flush_truth_chunk = spy
    srv.run()
    assert len(chunks_seen) >= 3 and chunks_seen == sorted(chunks_seen)  # flushed during the run, in order
    assert (tmp_path / "sim" / "truth.npz").exists() and not (tmp_path / "sim" / "truth.d").exists()
    whole = load_truth(tmp_path / "sim")
    assert set(whole) == set(TRUTH_KEYS) and whole["t_s"].size == pytest.approx(200, abs=2)  # 2 s at 100 Hz


def test_a_killed_server_leaves_chunks_that_load_truth_reads(tmp_path):
    # the server is "killed" after the loop: close() never runs, only the chunks flushed so far exist
    srv = _server(tmp_path / "sim", 2.0)
    srv.close = lambda: None  # what SIGKILL does to the final write
    srv.run()
    srv._flusher.join()
    sim = tmp_path / "sim"
    assert not (sim / "truth.npz").exists() and list((sim / "truth.d").glob("*.npz"))
    got = load_truth(sim)
    T = srv._truth
    n = got["t_s"].size
    assert 0.5 * len(T["t_s"]) <= n <= len(T["t_s"])  # everything up to the last statistics interval
    for k in TRUTH_KEYS:
        np.testing.assert_array_equal(got[k], np.array(T[k][:n]))
    (sim / "truth.d" / "99999.npz").write_bytes(b"PK\x03\x04 half a chunk")  # the one being written at the kill
    assert load_truth(sim)["t_s"].size == n
    for ap in srv.autopilots:
        ap.close()
    srv.monitor.close()
    srv.imu.close()
    srv.tlog.close()


def test_no_truth_at_all_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no truth recorded"):
        load_truth(tmp_path)
