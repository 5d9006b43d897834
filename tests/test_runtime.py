"""Allocator settings (t3dp_core.runtime): a camera cloud's buffers reuse memory in every node process."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import pytest

from t3dp_core.runtime import NODE, TRAINING, AllocatorSettings

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"), reason="glibc mallopt")

# What taking one 640 x 480 x 16 B camera cloud allocates: the DDS sample, the C message, the Python message, each
# ~4.9 MB, freed in turn (t3dp_core.runtime's module doc); page faults counted over 30 clouds after the first.
_CLOUDS = textwrap.dedent("""
    import resource, sys
    import numpy as np
    from t3dp_core.runtime import NODE, tune_allocator
    if sys.argv[1] == "node":
        assert tune_allocator(NODE)
    n = 640 * 480 * 16
    def take_cloud():
        sample = np.empty(n + 353, np.uint8); sample.fill(1)
        c_msg = np.empty(n + 96, np.uint8); c_msg[:] = sample[:n + 96]
        del sample
        py_msg = np.empty(n, np.uint8); py_msg[:] = c_msg[:n]
        del c_msg, py_msg
    take_cloud()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(30):
        take_cloud()
    print(resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before)
""")


def _page_faults(mode: str) -> int:
    out = subprocess.run([sys.executable, "-c", _CLOUDS, mode], capture_output=True, text=True, timeout=120, check=True)
    return int(out.stdout.strip())


def test_node_settings_let_cloud_sized_buffers_reuse_memory_instead_of_faulting_fresh_pages():
    default, node = _page_faults("default"), _page_faults("node")
    pages_per_cloud = 640 * 480 * 16 // 4096
    assert default > 30 * pages_per_cloud / 2, f"glibc's defaults should fault the clouds' pages, got {default}"
    assert node < 30 * pages_per_cloud / 50, f"NODE should reuse the heap blocks: {node} faults vs {default} by default"


_PEAK = textwrap.dedent("""
    import numpy as np
    from t3dp_core.runtime import NODE, release_free_memory, tune_allocator
    def rss_mb():
        return int(open("/proc/self/statm").read().split()[1]) * 4096 / 2**20
    assert tune_allocator(NODE)
    base = rss_mb()
    clouds = [np.ones(640 * 480 * 20, np.uint8) for _ in range(8)]  # a moment with 8 clouds alive (49 MB)
    del clouds
    kept = rss_mb() - base
    release_free_memory()
    print(kept, rss_mb() - base)
""")


def test_a_moment_with_many_clouds_alive_does_not_stay_in_a_nodes_memory_after_the_release():
    out = subprocess.run([sys.executable, "-c", _PEAK], capture_output=True, text=True, timeout=120, check=True)
    kept, after = map(float, out.stdout.split())
    assert kept > 40, f"NODE keeps freed blocks for reuse (below its 64 MB trim threshold), kept {kept:.1f} MB"
    assert after < 5, f"release_free_memory should hand them back, {after:.1f} MB still resident"


def test_every_node_process_runs_with_the_node_settings_also_when_it_cannot_start():
    code = ("from t3dp_nodes.runner import run_node; from t3dp_core.runtime import applied_allocator, NODE; "
            "rc = run_node(lambda: None, name='probe', args=['--ros-args', '--params-file', '/nonexistent.yaml']); "
            "print(rc, applied_allocator() == NODE)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.stdout.split() == ["1", "True"], out.stdout + out.stderr


def test_settings_are_checked_and_the_node_ones_keep_far_less_than_training():
    assert NODE.trim_threshold * 8 <= TRAINING.trim_threshold
    for bad in ({"mmap_threshold": 0, "trim_threshold": 1}, {"mmap_threshold": 64 * 2**20, "trim_threshold": 1},
                {"mmap_threshold": 1, "trim_threshold": 0}, {"mmap_threshold": 1, "trim_threshold": 1, "top_pad": -1}):
        with pytest.raises(ValueError, match="AllocatorSettings"):
            AllocatorSettings(**bad)


def test_bench_clouds_times_a_nodes_take_of_camera_clouds_with_both_allocators():
    """``t3dp bench clouds``: CPU per 6.1 MB cloud taken by a subscriber process with NODE and with glibc's defaults."""
    from t3dp_nodes.bench.clouds import bench_clouds

    out = bench_clouds(seconds=2.0, rate_hz=20.0, blocks=1, warmup=3)
    assert out["cloud_bytes"] == 640 * 480 * 20
    for key in ("clouds_taken", "baseline_clouds_taken"):
        assert out[key][0] >= 20, out  # 2 s at 20 Hz: most clouds arrive
    assert out["cpu_ms_per_cloud"] > 0 and out["baseline_cpu_ms_per_cloud"] > 0
    assert out["speedup"] == round(out["baseline_cpu_ms_per_cloud"] / out["cpu_ms_per_cloud"], 2)
    with pytest.raises(ValueError, match="rate_hz"):
        bench_clouds(rate_hz=0.0)


def test_bench_train_times_the_baseline_and_the_optimised_step_in_one_run():
    """``t3dp bench train --json``: both paths' samples/s from fresh processes and their ratio, with what each
    path does (the baseline is the step before the optimisations: dense point backward, AdamW loop)."""
    from t3dp_core.bench.training import bench_train

    out = bench_train(steps=1, rounds=1, warmup=0)
    assert out["baseline_samples_per_s"] > 0 and out["samples_per_s"] > 0
    assert out["speedup"] == pytest.approx(out["samples_per_s"] / out["baseline_samples_per_s"], rel=0.02)
    assert out["baseline"]["point_backward"] == "every point" and out["optimised"]["point_backward"] == "winning points"
    assert out["baseline"]["adamw"] == "loop" and out["optimised"]["adamw"] == "fused"
    stage1 = out["stage1"]  # stage I's step, timed the same way
    assert stage1["baseline_windows_per_s"] > 0 and stage1["windows_per_s"] > 0 and stage1["batch_size"] == 16
    assert stage1["speedup"] == pytest.approx(stage1["windows_per_s"] / stage1["baseline_windows_per_s"], rel=0.02)
    with pytest.raises(ValueError, match="steps"):
        bench_train(steps=0)
