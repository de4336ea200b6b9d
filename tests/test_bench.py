"""Smoke tests of the benchmark code (benchmarks/): seconds, never the benchmark itself (that is ``make bench``)."""

import csv
import json
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))

from benchmarks import bench  # noqa: E402
from benchmarks.baseline import EagerSACBC, EagerTD3BC, make_baseline, step_flops, step_matmuls  # noqa: E402
from znsac.agents import make_agent  # noqa: E402
from znsac.config import Config  # noqa: E402

torch.set_num_threads(1)
OBS, ACT = 5, 2


def data(n=64):
    return bench.synthetic_data(OBS, ACT, n, torch.device("cpu"))


class TestFlopCount:
    def test_td3bc_by_hand(self):
        # o=5, a=2, h=8, b=4. Critic step: target actor fwd (5x8, 8x8, 8x2), target critic fwd (7x8, 8x8,
        # 8x1, two heads), critic fwd + weight grads + input grads above layer 1. Actor step (every 2nd
        # update, weight 1/2): actor fwd + wgrad + igrad above layer 1; Q1 fwd + input grads of all layers.
        o, a, h, b = 5, 2, 8, 4
        actor = o * h + h * h + h * a
        head = (o + a) * h + h * h + h
        critic_step = actor + 2 * head + 2 * (2 * head + h * h + h)
        actor_step = 2 * actor + h * h + h * a + 2 * head
        assert step_flops("td3_bc", o, a, b, h) == pytest.approx(2 * b * (critic_step + actor_step / 2))

    def test_sac_actor_has_two_heads_of_output_and_eager_adds_critic_weight_grads(self):
        fused = step_flops("sac_bc", 17, 6)
        assert step_flops("znsac_bc", 17, 6) == fused
        assert step_flops("sac_bc", 17, 6, eager=True) > fused
        assert 0.5e9 < fused < 0.65e9  # the NOTES' "~600 MFLOP" of one SAC-BC step
        assert all(m in (1, 2) for m, *_ in step_matmuls("sac_bc", 17, 6))

    def test_matmul_shapes_keep_the_flops(self):
        for algo in bench.ALGOS:
            for k in (1, 4):
                shapes = bench.matmul_shapes(algo, 11, 3, k)
                total = sum(c * 2.0 * b * m * kk * n for b, m, kk, n, c in shapes)
                assert total == pytest.approx(k * step_flops(algo, 11, 3))
            eager = bench.matmul_shapes(algo, 11, 3, 1, eager=True)
            assert all(b == 1 for b, *_ in eager)


class TestBaseline:
    @pytest.mark.parametrize("algo", bench.ALGOS)
    def test_a_step_moves_the_critic_and_returns_tensors(self, algo):
        base = make_baseline(algo, data(), OBS, ACT)
        before = [p.detach().clone() for p in base.critic.parameters()]
        for _ in range(2):
            out = base.step()
        assert all(isinstance(v, torch.Tensor) and torch.isfinite(v) for v in out.values())
        assert all(not torch.equal(p, q) for p, q in zip(before, base.critic.parameters()))
        assert base.total_it == 2

    def test_networks_compute_what_the_stacked_ones_compute(self):
        """Same architecture: the baseline's weights copied into a K = 1 stacked agent give the same outputs."""
        base_td3, base_sac = EagerTD3BC(data(), OBS, ACT), EagerSACBC(data(), OBS, ACT)
        td3 = make_agent(Config(algo="td3_bc"), OBS, ACT, [0])
        sac = make_agent(Config(algo="sac_bc"), OBS, ACT, [0])
        with torch.no_grad():
            for layer, lin in zip(td3.actor.net.layers, (base_td3.actor.l1, base_td3.actor.l2, base_td3.actor.l3)):
                layer.weight.copy_(lin.weight.T[None]), layer.bias.copy_(lin.bias[None, None])
            c = base_td3.critic
            for i, layer in enumerate(td3.critic.net.layers):
                heads = ((c.l1, c.l4), (c.l2, c.l5), (c.l3, c.l6))[i]
                layer.weight.copy_(torch.stack([h.weight.T for h in heads]))
                layer.bias.copy_(torch.stack([h.bias[None] for h in heads]))
            trunk = (base_sac.actor.trunk[0], base_sac.actor.trunk[2])
            for layer, lin in zip(sac.actor.net.layers[:2], trunk):
                layer.weight.copy_(lin.weight.T[None]), layer.bias.copy_(lin.bias[None, None])
            head = sac.actor.net.layers[2]
            head.weight.copy_(torch.cat([base_sac.actor.mu.weight.T, base_sac.actor.log_std.weight.T], 1)[None])
            head.bias.copy_(torch.cat([base_sac.actor.mu.bias, base_sac.actor.log_std.bias])[None, None])
        s, a = torch.randn(7, OBS), torch.rand(7, ACT) * 2 - 1
        torch.testing.assert_close(td3.actor(s[None])[0], base_td3.actor(s))
        q1, q2 = base_td3.critic(s, a)
        torch.testing.assert_close(td3.critic(s[None], a[None])[0], torch.stack([q1[:, 0], q2[:, 0]]))
        mean, _ = sac.actor.distribution(s[None])
        torch.testing.assert_close(mean[0], base_sac.actor.mu(base_sac.actor.trunk(s)))


def test_tiny_run_writes_every_output(tmp_path):
    """Two algorithm/shape groups, K = 1 and 2, one round: the table, JSON and CSV are written and agree."""
    report = bench.main(["--tiny", "--quick", "--sections", "steps", "--dataset-n", "2000", "--min-rounds", "1",
                         "--max-rounds", "1", "--out", str(tmp_path)])
    rows = report["steps"]
    assert {(r["algo"], r["env"]) for r in rows} == {("td3_bc", "hopper"), ("sac_bc", "halfcheetah")}
    assert {r["k"] for r in rows} == {1, 2}
    for r in rows:
        assert r["ms_per_agent_step"] > 0 and r["baseline_ms"] > 0 and r["speedup"] > 0
        assert 0 < r["roofline_fraction"] and 0 < r["baseline_roofline_fraction"]
    stored = json.loads((tmp_path / "bench.json").read_text())
    assert stored["env"]["threads"] == 1 and len(stored["env"]["load_start"]) == 3
    with open(tmp_path / "bench.csv") as fh:
        table = list(csv.DictReader(fh))
    assert len(table) == len(rows) and float(table[0]["speedup"]) == pytest.approx(rows[0]["speedup"], abs=1e-4)
    text = (tmp_path / "table.txt").read_text()
    assert "speedup" in text and "td3_bc" in text and "Targets" not in text  # no K = 8 rows, no targets
    rendered = bench.main(["--render", str(tmp_path / "bench.json")])  # re-render, measuring nothing
    assert rendered["steps"] == stored["steps"] and (tmp_path / "table.txt").read_text() == text


def test_targets_summary_reads_k8_rows_and_figures():
    rows = [{"device": "cpu", "k": 8, "precision": "fp32", "algo": "sac_bc", "env": "hopper", "speedup": 1.6},
            {"device": "cpu", "k": 8, "precision": "bf16", "algo": "sac_bc", "env": "hopper", "speedup": 2.9},
            {"device": "cpu", "k": 4, "precision": "bf16", "algo": "sac_bc", "env": "hopper", "speedup": 9.0}]
    figs = [{"figure": "eval", "value": 1.2, "unit": "s", "target": 3.0},
            {"figure": "gen", "value": 6000.0, "unit": "transitions/s", "target": 10000.0}]
    met = [t["met"] for t in bench.targets_summary(rows, figs)]
    assert met == [True, False, True, False]


def test_update_replaces_only_the_sections_measured():
    stored = {"env": {"load_start": [5, 5, 5]}, "steps": [{"algo": "td3_bc"}],
              "figures": [{"figure": "online SAC updates/s", "value": 80.0},       # old rows: no section field
                          {"figure": "load a 1000k-transition file", "value": 2.9},
                          {"figure": "runner's load_training_data of the same file", "value": 3.0}]}
    new = {"env": {"load_start": [2, 2, 2], "load_end": [2, 2, 2], "wall_s": 20.0}, "loading_breakdown_s": {"x": 1}}
    fresh = [{"figure": "load a 1000k-transition file for training", "value": 1.1, "section": "loading"}]
    merged, steps, figs = bench.merge_update(stored, new, {"loading"}, [], fresh)
    assert steps == [{"algo": "td3_bc"}]  # steps not re-measured: kept
    assert [f["value"] for f in figs] == [80.0, 1.1]
    assert merged["env"]["load_start"] == [5, 5, 5] and merged["updates"][0]["sections"] == ["loading"]
    assert merged["loading_breakdown_s"] == {"x": 1}
