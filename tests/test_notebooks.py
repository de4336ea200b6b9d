"""The notebooks: nbval on each (smoke preset ``tiny``), a papermill run with a budget of its own,
their parameters and stored outputs, and the helpers of ``znsac.book`` they share."""

import json
import math
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import nbformat
import pandas as pd
import papermill
import pytest

from znsac import book, results
from znsac.config import Config
from znsac.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]
NOTEBOOKS = sorted((REPO / "notebooks").glob("*.ipynb"))
NAMES = [p.stem for p in NOTEBOOKS]
SANITIZE = REPO / "tests" / "nbval_sanitize.cfg"
CHECK_MARK = "# NBVAL_CHECK_OUTPUT"


def tiny_env():
    return {**os.environ, "ZNSAC_SMOKE_PRESET": "tiny"}


# --------------------------------------------------------------------------- the notebooks as files


def test_the_five_notebooks_exist():
    assert {"ablation", "rho_sweep", "gradient_sign", "table1", "figure2"} <= set(NAMES)


@pytest.mark.parametrize("path", NOTEBOOKS, ids=NAMES)
def test_one_parameters_cell_with_results_dir_and_smoke(path):
    nb = nbformat.read(path, as_version=4)
    tagged = [c for c in nb.cells if "parameters" in c.metadata.get("tags", [])]
    assert len(tagged) == 1, "exactly one cell tagged 'parameters' (papermill)"
    names = {line.split("=")[0].strip() for line in tagged[0].source.splitlines() if "=" in line}
    assert {"results_dir", "smoke", "smoke_preset"} <= names
    assert nb.metadata["kernelspec"]["name"] == "python3"


def test_ablation_has_the_parameters_of_the_issue():
    nb = nbformat.read(REPO / "notebooks" / "ablation.ipynb", as_version=4)
    params = next(c for c in nb.cells if "parameters" in c.metadata.get("tags", []))
    names = {line.split("=")[0].strip() for line in params.source.splitlines() if "=" in line}
    assert {"rho", "dataset", "algos", "steps", "seeds", "eval_every", "results_dir"} <= names


@pytest.mark.parametrize("path", NOTEBOOKS, ids=NAMES)
def test_committed_without_outputs_except_checked_cells(path):
    """Outputs are made at build time; only the cells nbval compares keep theirs (and must have one)."""
    nb = nbformat.read(path, as_version=4)
    for cell in nb.cells:
        if cell.cell_type != "code":
            continue
        if CHECK_MARK in cell.source:
            assert cell.outputs, f"{path.name}: a {CHECK_MARK} cell needs its stored output"
        else:
            assert not cell.outputs and cell.execution_count is None, f"{path.name}: strip the outputs"


@pytest.mark.parametrize("path", NOTEBOOKS, ids=NAMES)
def test_no_agg_backend(path):
    text = path.read_text()
    assert "matplotlib.use(" not in text and "MPLBACKEND" not in text


# --------------------------------------------------------------------------- nbval, smoke preset tiny


@pytest.fixture(scope="module")
def empty_results(tmp_path_factory):
    return tmp_path_factory.mktemp("no_results")


@pytest.mark.slow
@pytest.mark.parametrize("path", NOTEBOOKS, ids=NAMES)
def test_nbval(path, tmp_path, empty_results):
    """Each notebook runs top to bottom under nbval (``--nbval-lax``: the cells marked
    NBVAL_CHECK_OUTPUT must reproduce their stored output), on the ``tiny`` smoke set because the
    results directory it is given is empty."""
    prepared = tmp_path / path.name
    papermill.execute_notebook(str(path), str(prepared), prepare_only=True,
                               parameters={"smoke_preset": "tiny", "results_dir": str(empty_results)})
    cmd = [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--nbval-lax", "--nbval-current-env",
           "--nbval-sanitize-with", str(SANITIZE), "--nbval-cell-timeout", "600", "-o", "addopts=",
           "--rootdir", str(tmp_path), str(prepared)]
    proc = subprocess.run(cmd, cwd=REPO, env=tiny_env(), capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stdout[-6000:] + proc.stderr[-3000:]


@pytest.mark.slow
def test_papermill_with_a_budget_trains_only_what_is_missing(tmp_path):
    """``papermill ... -p steps N`` trains the runs of that budget into runs_dir; a second run of
    the same parameters finds them all and trains nothing."""
    dataset = book.smoke_dataset(book.smoke_preset("tiny"))
    params = {"steps": 60, "seeds": 1, "eval_every": 30, "eval_episodes": 1, "dataset": str(dataset),
              "algos": ["sac_bc"], "results_dir": str(tmp_path / "none"), "runs_dir": str(tmp_path / "runs"),
              "rho": 5.0}
    out = tmp_path / "ablation.ipynb"
    papermill.execute_notebook(str(REPO / "notebooks" / "ablation.ipynb"), str(out), parameters=params,
                               kernel_name="python3", progress_bar=False, cwd=str(REPO))
    found = results.find_runs(tmp_path / "runs")
    assert len(found) == 2  # SAC-BC and ZNSAC-BC, one seed
    assert {json.loads((p / "config.json").read_text())["config"]["rho"] for p in found} == {5.0}
    assert "training 1 run(s)" in json.dumps([c.outputs for c in nbformat.read(out, 4).cells if c.cell_type == "code"])
    papermill.execute_notebook(str(REPO / "notebooks" / "ablation.ipynb"), str(out), parameters=params,
                               kernel_name="python3", progress_bar=False, cwd=str(REPO))
    assert "training" not in "".join(o.get("text", "") for c in nbformat.read(out, 4).cells
                                     if c.cell_type == "code" for o in c.outputs)
    assert len(results.find_runs(tmp_path / "runs")) == 2


# --------------------------------------------------------------------------- znsac.book


def test_paper_table1_is_the_papers():
    t = book.paper_table1()
    assert len(t) == 40
    get = {(r.algo, r.env, r.kind): r.score for r in t.itertuples()}
    # a few cells read off the paper's Table 1
    assert get[("td3_bc", "ant", "expert")] == 117
    assert get[("td3_bc", "hopper", "medium-replay")] == 25
    assert get[("sac_bc", "hopper", "random")] == 33
    assert get[("sac_bc", "walker2d", "random")] == 2
    assert get[("sac_bc", "halfcheetah", "medium-expert")] == 90


def test_canonical_algo_and_labels():
    assert book.canonical_algo("sac_bc", "zscore") == "znsac_bc"
    assert book.canonical_algo("znsac_bc", "mean_abs") == "sac_bc"
    assert book.canonical_algo("td3_bc", "zscore") == "td3_bc"
    assert book.variant_label("sac_bc", "zscore") == "ZNSAC-BC"
    assert book.variant_label("td3_bc", "zscore") == "TD3-BC + z-score"
    assert book.variant_label("td3_bc", "mean_abs") == "TD3-BC"


def test_configs_of_a_variant_equal_the_algorithms_own():
    """SAC-BC with the z-score is exactly ZNSAC-BC's config, so both share one run directory."""
    a = book.make_config("sac_bc", "zscore", "hopper-medium", 2.5, 0)
    b = Config(algo="znsac_bc", dataset="hopper-medium", rho=2.5, seed=0)
    assert a == b
    assert book.run_dir_name(a) == book.run_dir_name(b)


def test_run_dir_name_differs_per_protocol():
    a = book.make_config("td3_bc", "mean_abs", "hopper-medium", 2.5, 0, steps=1000)
    b = book.make_config("td3_bc", "mean_abs", "hopper-medium", 2.5, 0, steps=2000)
    assert book.run_dir_name(a) != book.run_dir_name(b)
    assert book.run_dir_name(a) == book.run_dir_name(a.replace(device="cpu", threads=1))


def test_repo_path_is_relative_to_the_repository():
    assert book.repo_path("data/results") == REPO / "data" / "results"
    assert book.repo_path("/tmp/x") == Path("/tmp/x")


def test_fmt():
    assert book.fmt(1.234) == "1.2" and book.fmt(float("nan")) == "–" and book.fmt(-0.04) == "-0.0"
    assert book.fmt_steps(1_000_000) == "1M" and book.fmt_steps(2000) == "2k" and book.fmt_steps(250) == "250"
    assert book.as_seeds(3) == [0, 1, 2] and book.as_seeds([4, 7]) == [4, 7]



def test_final_metric_averages_the_last_or_first_fraction_of_each_run():
    rows = [{"run": run, "algo": "sac_bc", "q_normalization": "zscore", "variant": "ZNSAC-BC", "rho": 2.5,
             "seed": seed, "step": 10 * (i + 1), "alpha": base + i}
            for run, seed, base in (("a", 0, 0.0), ("b", 1, 100.0)) for i in range(10)]
    frame = pd.DataFrame(rows)
    final = book.final_metric(frame, "alpha", 0.2).set_index("run")["alpha"]
    assert final.to_dict() == {"a": 8.5, "b": 108.5}  # mean of the last 2 of 10 rows
    first = book.final_metric(frame, "alpha", 0.3, first=True).set_index("run")["alpha"]
    assert first.to_dict() == {"a": 1.0, "b": 101.0}  # mean of the first 3
    assert book.final_metric(frame, "alpha", 0.01)["alpha"].tolist() == [9.0, 109.0]  # at least one row

def test_weight_table_sets_the_z_scores_weight_beside_the_fixed_lambdas_per_dataset(tmp_path):
    # SAC-BC's weight 0.01 on both datasets; ZNSAC-BC's 0.06 on expert (6x) and 0.01 on medium (1x)
    for algo, dataset, weights, score in (("sac_bc", "halfcheetah-expert", (0.02, 0.01), 70.0),
                                          ("znsac_bc", "halfcheetah-expert", (0.02, 0.06), 1.0),
                                          ("sac_bc", "halfcheetah-medium", (0.05, 0.01), 40.0),
                                          ("znsac_bc", "halfcheetah-medium", (0.01, 0.01), 42.0)):
        for seed in (0, 1):
            run = fake_run(tmp_path, algo, dataset, seed, 1000, [0.0, score + seed, score - seed])
            rows = [{"step": 500 * (i + 1), "rl_weight": w, "q_mean": 2.5 / w} for i, w in enumerate(weights)]
            results.atomic_write_text(run / results.METRICS_FILE, results.rows_to_csv(rows))
    runs = book.Runs("study", book.find_study_runs(tmp_path, [("sac_bc", "mean_abs"), ("sac_bc", "zscore")]))
    sac, zn = book.variant_label("sac_bc", "mean_abs"), book.variant_label("sac_bc", "zscore")
    t = book.weight_table(runs.evals(), runs.metrics(), sac, zn, fraction=0.5)  # the last of 2 rows
    assert t["dataset"].tolist() == [book.canonical_dataset(d) for d in ("halfcheetah-expert", "halfcheetah-medium")]
    assert t["weight ratio"].tolist() == pytest.approx([6.0, 1.0])
    assert t[f"score {sac}"].tolist() == pytest.approx([70.0, 40.0])  # final 2 evals, mean over seeds
    assert t["score difference"].tolist() == pytest.approx([-69.0, 2.0])
    assert t[f"Q {zn}"].tolist() == pytest.approx([2.5 / 0.06, 250.0])
    assert book.weight_table(runs.evals(), runs.metrics(), sac, "TD3-BC").empty  # no runs of one side
    assert book.weight_table(runs.evals().iloc[:0], runs.metrics(), sac, zn).empty


def test_critic_runaway_measures_q_in_the_datas_discounted_reward_scale(tmp_path):
    # the data earn 1000 per episode of 1000 steps: r_bar = 1, and |r_bar| / (1 - 0.99) = 100
    data = {"return_mean": 1000.0, "episodes": 10, "samples": 10_000}
    fake_run(tmp_path, "td3_bc", "hopper-medium", 0, 1000, [1.0], dataset_meta=data, metrics={"q_mean": 250.0})
    fake_run(tmp_path, "td3_bc", "hopper-medium", 1, 1000, [1.0], dataset_meta=data, metrics={"q_mean": -5000.0})
    fake_run(tmp_path, "sac_bc", "hopper-medium", 0, 1000, [1.0], dataset_meta=data,
             metrics={"q_mean": 2000.0, "alpha": 40.0})
    fake_run(tmp_path, "td3_bc", "hopper-random", 0, 1000, [1.0],  # r_bar = -0.05: its size counts
             dataset_meta={"return_mean": -50.0, "episodes": 10, "samples": 10_000}, metrics={"q_mean": 10.0})
    fake_run(tmp_path, "td3_bc", "hopper-expert", 0, 1000, [1.0], metrics={"q_mean": 1e9})  # no returns: no ratio
    iql = fake_run(tmp_path, "iql", "hopper-medium", 0, 1000, [1.0], rho=1.0, dataset_meta=data, metrics={"q_mean": 250.0})
    stored = json.loads((iql / results.CONFIG_FILE).read_text())
    stored["meta"]["dataset"]["reward_scale"] = 4.0  # IQL's critic learns rewards 4 times larger: r_bar = 4
    results.atomic_write_json(iql / results.CONFIG_FILE, stored)
    runs = book.Runs("study", book.find_study_runs(tmp_path, [("td3_bc", "mean_abs"), ("sac_bc", "mean_abs"),
                                                               ("iql", "none")]))
    t = book.critic_runaway(runs.metrics()).set_index(["algo", "dataset_name", "seed"])
    ratio = {k: v for k, v in t["q_ratio"].items() if math.isfinite(v)}
    assert ratio == pytest.approx({("td3_bc", "znsac-hopper-medium-v5", 0): 2.5, ("td3_bc", "znsac-hopper-medium-v5", 1): 50.0,
                                   ("sac_bc", "znsac-hopper-medium-v5", 0): 20.0, ("td3_bc", "znsac-hopper-random-v5", 0): 2.0,
                                   ("iql", "znsac-hopper-medium-v5", 0): 0.625})
    assert sorted(k[:2] + (k[2],) for k, v in t["ran_away"].items() if v) == [
        ("sac_bc", "znsac-hopper-medium-v5", 0), ("td3_bc", "znsac-hopper-medium-v5", 1)]
    assert not t.loc[("td3_bc", "znsac-hopper-expert-v5", 0), "ran_away"]  # 1e9, but nothing to measure it by
    assert t.loc[("sac_bc", "znsac-hopper-medium-v5", 0), "alpha"] == 40.0
    assert math.isnan(t.loc[("td3_bc", "znsac-hopper-medium-v5", 0), "alpha"])
    assert book.critic_runaway(runs.metrics(), ratio=60.0)["ran_away"].sum() == 0  # the threshold is a parameter
    assert book.critic_runaway(runs.metrics().iloc[:0]).empty
    assert math.isnan(book.reward_per_step({}))  # no metadata
    # a run that recorded its transitions' mean reward (any dataset, D4RL's too): that, times its scale
    assert book.reward_per_step({"dataset": {"reward_mean": 0.5, "reward_scale": 4.0, "metadata": data}}) == 2.0
    # the tally counts the runs with a ratio, and names those without one
    assert book.runaway_tally(t.loc["td3_bc"].reset_index()) == "1 of 3 (1 without a ratio)"  # hopper-expert's
    assert book.runaway_tally(t.loc[["sac_bc"]]) == "1 of 1"
    assert book.runaway_tally(t.iloc[:0]) == "0 of 0"
    merged = pd.DataFrame({"run": ["a", "b"]}).merge(t.reset_index()[["run", "q_ratio", "ran_away"]], on="run", how="left")
    assert book.runaway_tally(merged) == "0 of 0 (2 without a ratio)"  # merged in from the scores: NaN, not ran away


def html_rows(outputs: str) -> list[list[str]]:
    """The text of each cell, row by row, of every HTML table in ``executed_outputs``' text."""
    rows = []
    for cell in json.loads(outputs):
        for out in cell:
            html = out.get("data", {}).get("text/html", "")
            html = "".join(html) if isinstance(html, list) else html
            for row in re.findall(r"<tr[^>]*>(.*?)</tr>", html, re.S):
                rows.append([re.sub(r"<[^>]+>", "", c).strip() for c in re.findall(r"<t[dh][^>]*>(.*?)</t[dh]>", row, re.S)])
    return rows


def executed_outputs(name: str, tmp_path, **parameters) -> str:
    """Every code cell's outputs of ``notebooks/<name>.ipynb`` run by papermill with ``parameters``, as one JSON text."""
    out = tmp_path / f"{name}.ipynb"
    papermill.execute_notebook(str(REPO / "notebooks" / f"{name}.ipynb"), str(out), parameters=parameters,
                               kernel_name="python3", progress_bar=False, cwd=str(REPO))
    return json.dumps([c.outputs for c in nbformat.read(out, 4).cells if c.cell_type == "code"], ensure_ascii=False)


def fake_run(root, algo, dataset, seed, steps, scores, rho=2.5, precision="fp32", dataset_meta=None, metrics=None,
             q_normalization=None, lengths=None, settings=None):
    """A finished run's records: its config, one evaluation per score and, with ``metrics`` (a column -> value
    dict), ten metrics.csv rows of those values; ``q_normalization`` other than the algorithm's own; ``lengths``:
    the episode lengths every evaluation records (``length_i`` columns); ``settings``: other Config fields."""
    cfg = Config(algo=algo, dataset=dataset, seed=seed, steps=steps, final_evals=2, rho=rho, precision=precision,
                 **({"q_normalization": q_normalization} if q_normalization else {}), **(settings or {}))
    run = root / book.run_dir_name(cfg)
    run.mkdir(parents=True)
    meta = {"env": "hopper"} | ({"dataset": {"metadata": dataset_meta}} if dataset_meta else {})
    results.atomic_write_json(run / results.CONFIG_FILE, {"config": cfg.to_dict(), "meta": meta})
    rows = [{"step": (i + 1) * steps // len(scores), "wall_s": float(i), "return_mean": 1.0, "score": s}
            | {f"length_{j}": n for j, n in enumerate(lengths or [])} for i, s in enumerate(scores)]
    results.atomic_write_text(run / results.EVALS_FILE, results.rows_to_csv(rows))
    if metrics:
        results.atomic_write_text(run / results.METRICS_FILE, results.rows_to_csv(
            [{"step": (i + 1) * steps // 10, **metrics} for i in range(10)]))
    results.atomic_write_json(run / results.DONE_FILE, {"status": "done", "steps": steps, "wall_s": 2.0})
    return run


def test_study_runs_are_read_and_the_largest_budget_kept(tmp_path):
    fake_run(tmp_path, "td3_bc", "hopper-medium", 0, 1000, [1.0, 2.0, 3.0])
    fake_run(tmp_path, "td3_bc", "znsac-hopper-medium-v5", 1, 1000, [3.0, 4.0, 5.0])
    fake_run(tmp_path, "td3_bc", "hopper-medium", 0, 100, [9.0])            # smaller budget: dropped
    fake_run(tmp_path, "sac_bc", "hopper-medium", 0, 1000, [7.0, 8.0])      # another variant
    fake_run(tmp_path, "td3_bc", "hopper-medium", 0, 1000, [0.0, 0.0], rho=5.0)
    runs = book.get_runs([("td3_bc", "mean_abs")], dataset="hopper-medium", rhos=[2.5], results_dir=str(tmp_path))
    assert runs.source == "study" and len(runs.records) == 2
    t = results.table1(runs.evals(), group=("variant", "dataset_name"))
    assert t["mean"].tolist() == [(2.5 + 4.5) / 2] and t["dataset_name"].tolist() == ["znsac-hopper-medium-v5"]
    assert "Committed run records" in book.banner_html(runs)
    with pytest.raises(Exception, match="no finished runs"):
        book.get_runs([("znsac_bc", "zscore")], dataset="hopper-medium", rhos=[2.5], results_dir=str(tmp_path),
                      smoke=False)


def hopper_medium_recipe() -> tuple[dict, dict]:
    """The committed hopper-medium's manifest entry, and its recipe as a dataset file's metadata has it (an entry
    without ``arithmetic`` is native: the field is left out as the entry leaves it out)."""
    from znsac import generate

    entry = generate.manifest_datasets(book.MANIFEST)["znsac-hopper-medium-v5"]
    (policy, sha), = entry["made_from"].items()
    md = {f: entry[f] for f in generate.RECIPE_FIELDS if f in entry}
    return entry, md | {"kind": "medium", "medium_policy": policy, "medium_policy_sha256": sha}


def test_a_run_on_another_draw_of_a_committed_dataset_is_not_read(tmp_path):
    """The committed hopper-medium's recipe with other arrays (as the AMD EPYC of session 10 drew it)."""
    from znsac import generate

    entry, md = hopper_medium_recipe()
    fake_run(tmp_path, "td3_bc", "hopper-medium", 0, 1000, [1.0], dataset_meta=md | {"array_hash": entry["array_hash"]})
    fake_run(tmp_path, "td3_bc", "hopper-medium", 1, 1000, [2.0], dataset_meta=md | {"array_hash": "f" * 64})
    fake_run(tmp_path, "td3_bc", "hopper-medium", 2, 1000, [3.0], dataset_meta=md | {"array_hash": "f" * 64,
                                                                                     "size_requested": 5000})
    recs = book.find_study_runs(tmp_path, [("td3_bc", "mean_abs")])
    assert sorted(r.config["seed"] for r in recs) == [0, 2]  # seed 2's dataset is another recipe, not a draw
    assert generate.other_draw(md | {"array_hash": "f" * 64}, entry) and not generate.other_draw(md, None)
    other_recipe = md | {"array_hash": "f" * 64, "size_requested": 5000}
    assert not generate.other_draw(other_recipe, entry) and generate.other_arrays(other_recipe, entry)
    assert not generate.other_arrays(md | {"array_hash": entry["array_hash"]}, entry)
    assert not generate.other_arrays(md, entry) and not generate.other_arrays(other_recipe, None)  # nothing to compare


def test_draw_comparison_puts_each_run_on_another_draw_beside_its_committed_twin(tmp_path):
    entry, md = hopper_medium_recipe()
    md = md | {"samples": 999_707}
    study, variant = tmp_path / "results", tmp_path / "variants"
    assert book.draw_comparison(variant, study)[1] is None  # nothing yet
    for seed, (committed, other) in enumerate([(28.0, 30.0), (28.5, 29.5), (27.5, 31.0)]):
        fake_run(study, "sac_bc", "hopper-medium", seed, 1000, [committed, committed],
                 dataset_meta=md | {"array_hash": entry["array_hash"], "return_mean": 841.9})
        fake_run(variant, "sac_bc", "/elsewhere/znsac_hopper_medium-v5.hdf5", seed, 1000, [other, other],
                 dataset_meta=md | {"array_hash": "c583d4e51f7e" + "0" * 52, "return_mean": 841.8})
    fake_run(variant, "td3_bc", "/elsewhere/znsac_hopper_medium-v5.hdf5", 0, 1000, [5.0, 5.0],  # no twin: left out
             dataset_meta=md | {"array_hash": "c583d4e51f7e" + "0" * 52})
    per_run, cmp = book.draw_comparison(variant, study)
    assert list(per_run["draw"]) == ["committed"] * 3 + ["other"] * 3 and set(per_run["variant"]) == {"SAC-BC"}
    assert list(per_run["arrays"]) == [entry["array_hash"][:12]] * 3 + ["c583d4e51f7e"] * 3
    assert cmp.effect == pytest.approx((30.0 + 29.5 + 31.0) / 3 - 28.0) and cmp.low < cmp.effect < cmp.high
    assert cmp.tasks == ["SAC-BC on znsac-hopper-medium-v5"]
    # and the study's own pages never see the other draw
    assert book.find_study_runs(variant, [("sac_bc", "mean_abs"), ("td3_bc", "mean_abs")]) == []


def test_reproduction_table_counts_each_machines_re_makings_of_each_dataset(tmp_path):
    from znsac import generate

    manifest = tmp_path / "manifest.json"
    assert book.reproduction_table(manifest).empty
    entry, md = hopper_medium_recipe()
    zen3 = {"model_name": "AMD EPYC", "vendor": "AuthenticAMD", "family": "25", "model": "1", "stepping": "1",
            "isa": ["avx2"]}
    xeon = {**zen3, "model_name": "Intel Xeon", "family": "6", "model": "143", "isa": ["avx2", "avx512f"]}

    def record(name, cpu, arrays, file, day, preload=""):
        rec = {**generate.reproduction_record(name, {"array_hash": "a" * 64 if arrays else "b" * 64},
                                              {**entry, "array_hash": "a" * 64, "file_sha256": "c" * 64},
                                              file_sha256=None if file is None else ("c" if file else "d") * 64),
               "cpu": cpu, "environment": {"LD_PRELOAD": preload} if preload else {}, "time": f"2026-12-{day}T00:00:00Z"}
        generate.write_reproduction(rec, manifest)

    record("znsac-hopper-medium-v5", zen3, False, None, 10)
    record("znsac-hopper-medium-v5", zen3, False, None, 19)
    record("znsac-hopper-medium-v5", xeon, True, True, 12)
    record("znsac-hopper-medium-v5", xeon, True, None, 13)  # a verify: no file
    record("znsac-ant-random-v5", zen3, True, True, 19, preload="/x/mkl_intel_cpu.so")
    t = book.reproduction_table(manifest)
    assert list(t["dataset"]) == ["ant-random", "hopper-medium", "hopper-medium"]
    ant, amd, intel = t.to_dict("records")
    assert (ant["forward pass"], ant["MKL's Intel kernels"], ant["arrays reproduced"]) == ("none", "preloaded", "1 of 1")
    assert amd["CPU"] == "AMD EPYC (family 25, model 1)" and amd["ISA"] == "avx2" and amd["forward pass"] == "native"
    assert (amd["re-makings"], amd["arrays reproduced"], amd["file bytes reproduced"], amd["last"]) == (
        2, "0 of 2", "no file written", "2026-12-19")
    assert (intel["arrays reproduced"], intel["file bytes reproduced"], intel["ISA"]) == ("2 of 2", "1 of 1", "avx2 avx512f")


def test_a_run_found_twice_counts_once(tmp_path):
    a = fake_run(tmp_path / "table1", "td3_bc", "hopper-medium", 0, 1000, [1.0, 2.0])
    b = fake_run(tmp_path / "ablation", "td3_bc", "znsac-hopper-medium-v5", 0, 1000, [1.0, 2.0])  # the same run
    fake_run(tmp_path / "ablation", "td3_bc", "hopper-medium", 1, 1000, [3.0, 4.0])
    recs = book.find_study_runs(tmp_path, [("td3_bc", "mean_abs")])
    assert len(recs) == 2 and sorted(r.config["seed"] for r in recs) == [0, 1]
    assert {str(r.path) for r in recs if r.config["seed"] == 0} <= {str(a), str(b)}



def test_baselines_have_no_rho_and_are_found_at_any(tmp_path):
    """IQL and BCQ keep their placeholder rho: a notebook asking for rho 2.5 builds their configs and
    finds their records all the same (Table 1 and Figure 2 show them beside the RL-BC algorithms)."""
    cfg = book.make_config("iql", "none", "hopper-medium", 2.5, 0, steps=100)
    assert cfg.rho == 1.0 and book.make_config("td3_bc", "mean_abs", "hopper-medium", 5.0, 0).rho == 5.0
    root = tmp_path / "table1"
    run = root / book.run_dir_name(cfg)
    run.mkdir(parents=True)
    results.atomic_write_json(run / results.CONFIG_FILE, {"config": cfg.to_dict(), "meta": {"env": "hopper"}})
    results.atomic_write_text(run / results.EVALS_FILE, results.rows_to_csv([{"step": 100, "score": 1.0}]))
    results.atomic_write_json(run / results.DONE_FILE, {"status": "done", "steps": 100, "wall_s": 1.0})
    fake_run(root, "td3_bc", "hopper-medium", 0, 1000, [1.0], rho=1.0)  # an RL-BC run at another rho stays out
    recs = book.find_study_runs(tmp_path, [("iql", "none"), ("td3_bc", "mean_abs")], rhos=[2.5])
    assert [r.config["algo"] for r in recs] == ["iql"]

def test_compute_table(tmp_path):
    fake_run(tmp_path, "td3_bc", "hopper-medium", 0, 1000, [1.0])
    fake_run(tmp_path, "td3_bc", "hopper-medium", 1, 1000, [1.0])
    source, recs = book.all_records(tmp_path)
    t = book.compute_table(recs)
    assert source == "study"
    assert t["runs"].tolist() == [2] and t["steps"].tolist() == [2000]
    assert t["s per 1k steps"].tolist() == [pytest.approx(2.0)]
    assert t["device"].tolist() == ["? (not recorded)"]
    # a run whose sweep attempt recorded its CPU: its rate is not pooled with the other machine's
    from znsac import sweep

    sweep._append_attempt(recs[1].path, {"event": "end", "status": "done", "cpu": "Xeon @ 2.00GHz"})
    t = book.compute_table(book.all_records(tmp_path)[1])
    assert t["device"].tolist() == ["? (Xeon @ 2.00GHz)", "? (not recorded)"] and t["runs"].tolist() == [1, 1]
    # MKL's Intel kernels preloaded on an AMD CPU (study/mkl_intel_cpu.c) change the speed: not pooled either
    lib = "/root/znsac_runs/lib/mkl_intel_cpu.so"
    # (from_step, preloaded) of each attempt: with it from the start; with it only after an attempt without it
    for run, starts in ((recs[0], [(0, True)]), (recs[1], [(0, False), (500, True)])):
        for from_step, preloaded in starts:
            sweep._append_attempt(run.path, {"event": "start", "from_step": from_step,
                                             **({"ld_preload": lib} if preloaded else {})})
        sweep._append_attempt(run.path, {"event": "end", "status": "done", "cpu": "AMD EPYC"})
    assert sorted(book.compute_table(book.all_records(tmp_path)[1])["device"]) == [
        "? (AMD EPYC, MKL's Intel kernels (part of the run))", "? (AMD EPYC, MKL's Intel kernels)"]



def test_stacking_table_sets_a_stack_per_run_against_single_runs_of_its_machine(tmp_path):
    def run(seed, wall_s, stacked, algo="td3_bc"):
        r = fake_run(tmp_path, algo, "hopper-medium", seed, 1000, [1.0])
        results.atomic_write_json(r / results.DONE_FILE, {"status": "done", "steps": 1000, "wall_s": wall_s,
                                                          "stacked_runs": stacked})

    run(0, 4.0, 1)                  # a single run: 4 s per 1k steps
    run(1, 9.0, 3)                  # one of a stack of 3 in 9 s: 3 s per run
    run(2, 9.0, 3)
    run(3, 5.0, 1, algo="sac_bc")   # SAC-BC has no stack: no row
    recs = book.all_records(tmp_path)[1]
    by_stack = book.compute_table(recs, by_stack=True)
    assert sorted(zip(by_stack["algorithm"], by_stack["runs per process"], by_stack["runs"])) == [
        ("SAC-BC", 1, 1), ("TD3-BC", 1, 1), ("TD3-BC", 3, 2)]
    assert "runs per process" not in book.compute_table(recs)  # pooled as before
    t = book.stacking_table(recs)
    assert t["algorithm"].tolist() == ["TD3-BC", "TD3-BC"] and t["runs per process"].tolist() == [1, 3]
    assert t["s per 1k steps"].tolist() == [pytest.approx(4.0), pytest.approx(3.0)]
    assert t["cost per run against a single run"].tolist() == [pytest.approx(1.0), pytest.approx(0.75)]
    # a stack on another machine is not set against this machine's single run
    from znsac import sweep

    for r in recs:
        if r.done["stacked_runs"] == 3:
            sweep._append_attempt(r.path, {"event": "end", "status": "done", "cpu": "Xeon @ 2.80GHz"})
    assert book.stacking_table(book.all_records(tmp_path)[1]).empty

def test_manifest_tables(tmp_path):
    assert book.manifest_tables(tmp_path / "missing.json") is None
    m = {"datasets": {"znsac-hopper-random-v5": {"samples": 10, "episodes": 2, "return_mean": 18.0, "return_std": 1.0,
                                                 "normalized_d4rl_mean": 1.2, "normalized_d4rl_std": 0.1},
                      "znsac-hopper-medium-v5": {"samples": 10}, "znsac-hopper-expert-v5": {"arithmetic": "portable"}},
         "tasks": {"hopper": {"env_id": "Hopper-v5", "random": {"mean": 18.0}, "expert_sampled": {"mean": 3000.0},
                              "expert_det": {"mean": 3100.0}}}}
    (tmp_path / "m.json").write_text(json.dumps(m))
    datasets, tasks = book.manifest_tables(tmp_path / "m.json")
    assert list(datasets["kind"]) == ["expert", "medium", "random"]  # Table 1's order
    assert datasets.loc[2, "samples"] == 10
    assert list(datasets["forward pass"]) == ["portable", "native", "none"]  # native: an entry without the field
    assert tasks.loc[0, "our expert return (sampled)"] == 3000.0
    assert tasks.loc[0, "D4RL expert (REF_MAX)"] == pytest.approx(3234.3)


@pytest.mark.slow
def test_notebooks_read_records_when_there_are_some(tmp_path):
    """Given a results directory with finished runs (here the tiny smoke set's), the notebooks read
    them as study results: no smoke banner, nothing trained, Table 1's CSV where it is told."""
    smoke = book.get_runs([book.algo_variant(a) for a in ("td3_bc", "sac_bc", "znsac_bc")], dataset=None,
                          rhos=[2.5], preset="tiny", smoke=True)  # the smoke set, whatever data/results holds
    records = tmp_path / "results"
    for rec in smoke.records:
        shutil.copytree(rec.path, records / rec.path.name)
    # and a run that diverged before its first evaluation: no score, left out of Table 1
    bad = book.make_config("td3_bc", "mean_abs", smoke.records[0].config["dataset"], 2.5, 7,
                           steps=smoke.records[0].config["steps"])
    (records / "bad").mkdir()
    results.atomic_write_json(records / "bad" / results.CONFIG_FILE, {"config": bad.to_dict(), "meta": {"env": "hopper"}})
    results.atomic_write_text(records / "bad" / results.EVALS_FILE, "")
    results.atomic_write_json(records / "bad" / results.DONE_FILE, {"status": "diverged", "steps": 3})
    csv_path = tmp_path / "table1.csv"
    for name, params in (("table1", {"table_csv": str(csv_path)}), ("figure2", {}),
                         ("ablation", {"dataset": "hopper-random", "algos": ["sac_bc"]})):
        out = tmp_path / f"{name}.ipynb"
        papermill.execute_notebook(str(REPO / "notebooks" / f"{name}.ipynb"), str(out),
                                   parameters={"results_dir": str(records), **params}, kernel_name="python3",
                                   progress_bar=False, cwd=str(REPO))
        outputs = json.dumps([c.outputs for c in nbformat.read(out, 4).cells if c.cell_type == "code"])
        assert "Committed run records" in outputs and "Smoke run, not study results" not in outputs, name
        assert "run(s) of" not in outputs, name  # nothing trained
    written = pd.read_csv(csv_path)
    assert set(written["algo"]) == {"td3_bc", "sac_bc", "znsac_bc"}
    assert (written["dataset"] == "znsac-hopper-random-v5").all()
    assert sorted(zip(written["algo"], written["n_seeds"], written["n_scored"])) == [
        ("sac_bc", 2, 2), ("td3_bc", 3, 2), ("znsac_bc", 2, 2)]


@pytest.mark.slow
def test_table1_sets_behaviour_cloning_beside_the_rl_bc_agents_on_ant(tmp_path):
    """The grid bc_reference's runs (TD3-BC at rho = 0) are read beside Table 1's runs on the same datasets,
    and the verdict "behaviour cloning beats TD3-BC" is computed from them (here BC is 50 points higher).
    The grid rho_ant's runs (TD3-BC at rho 0.5 and 1) make the score against rho, 0 to 2.5, with its verdicts."""
    logged = lambda q, mse: {"q_pi_mean": q, "bc_mse": mse}  # noqa: E731 -- the critic's value rises with rho
    ant_expert = {"return_mean": 3500.0, "episodes": 10, "samples": 10_000}  # r_bar = 3.5
    for seed in (0, 1, 2):
        fake_run(tmp_path / "bc_reference", "td3_bc", "ant-expert", seed, 1000, [88.0 + seed, 90.0 + seed], rho=0.0,
                 metrics=logged(260.0 + seed, 0.018), lengths=[1000, 250])  # one of two episodes falls
        fake_run(tmp_path / "rho_ant", "td3_bc", "ant-expert", seed, 1000, [70.0 + seed, 72.0 + seed], rho=0.5,
                 metrics=logged(290.0 + seed, 0.019))
        fake_run(tmp_path / "rho_ant", "td3_bc", "ant-expert", seed, 1000, [50.0 + seed, 52.0 + seed], rho=1.0,
                 metrics=logged(310.0 + seed, 0.02))
        fake_run(tmp_path / "table1", "td3_bc", "ant-expert", seed, 1000, [38.0 + seed, 40.0 + seed],
                 metrics=logged(360.0 + seed, 0.022) | {"q_mean": 360.0 + seed}, dataset_meta=ant_expert)
        # the grid ant_falls, 20 episodes an evaluation: behaviour cloning falls in 1 of 20, TD3-BC at 2.5 in 8 + seed
        fake_run(tmp_path / "ant_falls", "td3_bc", "ant-expert", seed, 1000, [85.0, 85.0], rho=0.0,
                 lengths=[1000] * 19 + [300], settings={"eval_episodes": 20})
        fake_run(tmp_path / "ant_falls", "td3_bc", "ant-expert", seed, 1000, [35.0, 35.0],
                 lengths=[1000] * (12 - seed) + [400] * (8 + seed), settings={"eval_episodes": 20})
    # SAC-BC's critic ran away: 50,000 against |r_bar| / (1 - 0.99) = 350
    fake_run(tmp_path / "table1", "sac_bc", "ant-expert", 0, 1000, [30.0, 32.0], dataset_meta=ant_expert,
             metrics={"q_mean": 50_000.0, "alpha": 80.0})
    outputs = executed_outputs("table1", tmp_path, results_dir=str(tmp_path), table_csv=str(tmp_path / "t.csv"))
    assert "no runs of the grid bc_reference" not in outputs
    assert "BC (TD3-BC, ρ = 0)" in outputs and "90.0 [89.0, 91.0] (3)" in outputs  # BC's cell, its 3 seeds
    assert "supported: +50.0" in outputs  # BC − TD3-BC over the one dataset
    assert "no runs of the grid rho_ant" not in outputs
    for rho, shown in ((0.5, "72.0 [71.0, 73.0] (3)"), (1.0, "52.0 [51.0, 53.0] (3)")):
        assert f"TD3-BC, ρ = {rho:g}" in outputs and shown in outputs
    assert "supported: +32.0" in outputs and "supported: +18.0" in outputs  # rho 0.5 − 2.5, then BC − rho 0.5
    assert ("as ρ goes 0 → 0.5 → 1 → 2.5, the critic's value of its own policy goes 261.0 → 291.0 → 311.0 → 361.0 "
            "while the score goes 90.0 → 72.0 → 52.0 → 40.0: the critics rank their policies in the reverse order of "
            "their scores; the BC term goes 0.018 → 0.019 → 0.020 → 0.022") in outputs
    assert "As ρ goes 0 → 0.5 → 1 → 2.5, the critic's" in outputs  # printed on the page too
    assert ("the critic ran away (its final mean Q over 10 times |r̄|/(1−γ)) in 1 of 4 runs with that ratio "
            "(SAC-BC 1 of 1, TD3-BC 0 of 3): SAC-BC on znsac-ant-expert-v5 (1 of 1 seeds, score 31.0). Among the runs "
            "below the threshold the largest ratio is 1.03; among those above it the smallest is 143") in outputs
    assert "in 1 of the 2 lower cells at least one seed's critic ran away" in outputs  # ant-expert's two paper cells
    assert ("BC (TD3-BC, ρ = 0) on znsac-ant-expert-v5: 50% of the final evaluations' episodes fell (score 90.0, "
            "3 runs)") in outputs  # the only runs with lengths
    falls_row = ["znsac-ant-expert-v5", "BC (TD3-BC, ρ = 0)", "3 of 3", "90.0", "50%", "625"]  # (1000 + 250) / 2
    assert any(row[-len(falls_row):] == falls_row for row in html_rows(outputs))  # the falls table's row
    # the grid ant_falls: its own rows (45% fell at 2.5: 8, 9 and 10 of 20), kept out of every other cell (BC's
    # cell above has its 3 seeds, not 6), and the verdict on the share fallen, 45% - 5%
    for arm, fell, length in (("BC (TD3-BC, ρ = 0), grid ant_falls", "5%", "965"),
                              ("TD3-BC, ρ = 2.5, grid ant_falls", "45%", "730")):
        row = ["znsac-ant-expert-v5", arm, "3 of 3", "85.0" if arm.startswith("BC") else "35.0", fell, length]
        assert any(r[-len(row):] == row for r in html_rows(outputs)), row
    assert "supported: +40.0" in outputs and "percentage points of the episodes" in outputs
    assert "the falls of 9" in outputs  # 3 + the 6 of ant_falls: and the check cell recomputed each from its evals.csv
    written = pd.read_csv(tmp_path / "t.csv")
    assert sorted(zip(written["algo"], written["n_seeds"])) == [("sac_bc", 1), ("td3_bc", 3)]  # Table 1 keeps rho 2.5


@pytest.mark.slow
def test_rho_sweep_says_beside_its_verdict_where_the_critic_ran_away(tmp_path):
    """SAC-BC at rho 0.5 and 2.5 on hopper-medium; at 0.5 two of three critics ran away (Q of 1e6 against the
    data's |r_bar| / (1 - 0.99) = 300), and the score at 2.5 is 10 points higher."""
    data = {"return_mean": 3000.0, "episodes": 10, "samples": 10_000}  # r_bar = 3
    for seed, q_low in enumerate((1e6, 2e6, 250.0)):
        fake_run(tmp_path, "sac_bc", "hopper-medium", seed, 1000, [20.0 + seed, 20.0 + seed], rho=0.5,
                 dataset_meta=data, metrics={"q_mean": q_low, "alpha": 5.0, "bc_mse": 0.1, "rl_weight": 0.01})
        fake_run(tmp_path, "sac_bc", "hopper-medium", seed, 1000, [30.0 + seed, 30.0 + seed], rho=2.5,
                 dataset_meta=data, metrics={"q_mean": 150.0, "alpha": 0.4, "bc_mse": 0.06, "rl_weight": 0.02})
    outputs = executed_outputs("rho_sweep", tmp_path, results_dir=str(tmp_path), dataset="hopper-medium")
    assert ("SAC-BC, final mean Q at ρ = 0.5 against 2.5: znsac-hopper-medium-v5 1e+06 (ran away: 2 of 3) against "
            "150 (ran away: 0 of 3)") in outputs
    assert "SAC-BC, ρ = 2.5 against 0.5: supported: +10.0" in outputs


@pytest.mark.slow
def test_ablation_counts_the_critics_that_ran_away_without_the_tuned_temperature(tmp_path):
    """On hopper-medium (|r_bar| / (1 - 0.99) = 300): ZNSAC-BC's critic runs away (Q 1e6) in 1 of 3 seeds with the
    temperature tuned, in none with it held at 0.2, and TD3-BC + z-score's, which has no temperature, in 2 of 3."""
    data = {"return_mean": 3000.0, "episodes": 10, "samples": 10_000}
    logged = lambda q, alpha=None: {"q_mean": q, "rl_weight": 0.01, "bc_mse": 0.1} | (  # noqa: E731
        {"alpha": alpha} if alpha is not None else {})
    for seed in (0, 1, 2):
        fake_run(tmp_path / "ablation", "td3_bc", "hopper-medium", seed, 1000, [30.0, 30.0], dataset_meta=data,
                 metrics=logged(150.0))
        fake_run(tmp_path / "ablation", "sac_bc", "hopper-medium", seed, 1000, [28.0, 28.0], dataset_meta=data,
                 metrics=logged(140.0, 0.4))
        fake_run(tmp_path / "ablation", "td3_bc", "hopper-medium", seed, 1000, [5.0, 5.0], dataset_meta=data,
                 metrics=logged(1e6 if seed < 2 else 200.0), q_normalization="zscore")
        fake_run(tmp_path / "ablation", "znsac_bc", "hopper-medium", seed, 1000, [12.0, 12.0], dataset_meta=data,
                 metrics=logged(1e6 if seed == 0 else 200.0, 50.0))
        fixed = fake_run(tmp_path / "alpha_fixed", "znsac_bc", "hopper-medium", seed, 1000, [26.0, 26.0],
                         dataset_meta=data, metrics=logged(250.0, 0.2))
        cfg = json.loads((fixed / results.CONFIG_FILE).read_text())
        cfg["config"].update(auto_alpha=False, alpha_init=0.2)
        results.atomic_write_json(fixed / results.CONFIG_FILE, cfg)
    outputs = executed_outputs("ablation", tmp_path, results_dir=str(tmp_path), dataset="hopper-medium")
    assert ("on znsac-hopper-medium-v5, the critic ran away in 0 of 3 ZNSAC-BC seeds with α held at 0.2, against "
            "1 of 3 with α tuned, and in 2 of 3 seeds of TD3-BC + z-score, which has no temperature") in outputs


def test_behaviour_table_and_curves(tmp_path):
    folder = tmp_path / "hopper"
    folder.mkdir()
    ret = lambda m: {"mean": m, "normalized_d4rl": m / 10}  # noqa: E731
    (folder / "behaviour.json").write_text(json.dumps({
        "task": "hopper", "env_id": "Hopper-v5",
        "run": {"env_steps": 30, "wall_s": 7200.0, "progress": "training_progress.csv"},
        "expert": {"env_step": 30, "return_sampled": ret(3000.0), "return_det": ret(3100.0)},
        "medium": {"env_step": 10, "return_sampled": ret(1000.0)},
        "medium_replay": {"samples": 9000, "episodes": 90},
        "selection": {"medium_rule": "earliest snapshot in the band"}}))
    (folder / "training_progress.csv").write_text(
        "env_step,return_sampled,return_det\n10,1000,900\n20,2000,2100\n30,3000,3100\n")
    t = book.behaviour_table(tmp_path)
    assert t.loc[0, "SAC hours"] == 2.0 and t.loc[0, "medium / expert"] == pytest.approx(1 / 3)
    c = book.behaviour_curves(tmp_path)
    assert c["role"].tolist() == ["medium", "", "expert"] and set(c["task"]) == {"hopper"}
    assert book.behaviour_table(tmp_path / "none").empty and book.behaviour_curves(tmp_path / "none").empty


def test_study_progress_counts_finished_and_shared_runs(tmp_path):
    from znsac import sweep

    parts = len(book.STUDY_PARTS)
    assert book.study_progress(tmp_path)["finished"].tolist() == [0] * parts
    assert book.study_progress(tmp_path)["of them bf16"].tolist() == [0] * parts
    for seed in (0, 1, 2):
        (spec,) = sweep.expand("table1", "reduced", tmp_path, datasets="hopper-medium", algos="td3_bc", seeds=str(seed))
        spec.out.mkdir(parents=True)
        results.atomic_write_json(spec.out / results.CONFIG_FILE, {"config": spec.config.to_dict(), "meta": {}})
        results.atomic_write_json(spec.out / results.DONE_FILE, {"status": "done", "steps": spec.config.steps})
    p = book.study_progress(tmp_path).set_index("grid", append=True)
    table1, baselines, ablation, rho, alpha_fixed, *side = p["finished"].tolist()
    # a fixed temperature is another run, and so are 20 evaluation episodes (ant_falls)
    assert (table1, baselines, rho, alpha_fixed, *side) == (3, 0, 0, 0, 0, 0, 0, 0, 0)
    assert ablation == 3  # TD3-BC at rho 2.5 on hopper-medium is also the ablation's fixed-lambda TD3-BC
    assert p["runs"].tolist() == [180, 120, 36, 90, 18, 6, 3, 6, 6, 6]
    assert p["datasets complete"].tolist()[0] == "0 of 20"
    # a run on another draw of the committed dataset is not the study's (find_study_runs)
    entry, md = hopper_medium_recipe()
    for arrays, counted in (("f" * 64, 2), (entry["array_hash"], 3)):
        results.atomic_write_json(spec.out / results.CONFIG_FILE, {"config": spec.config.to_dict(), "meta": {
            "dataset": {"metadata": md | {"array_hash": arrays}}}})
        table1, _, ablation, *_ = book.study_progress(tmp_path)["finished"].tolist()
        assert table1 == ablation == counted



def test_study_progress_says_which_hours_left_need_the_native_datasets(tmp_path, monkeypatch):
    # an entry without the field was made native (before it existed); a random or medium-replay dataset takes
    # no forward pass, whatever its entry says; a dataset the manifest lacks would be made portable
    manifest = tmp_path / "manifest.json"
    manifest.write_text(json.dumps({"datasets": {
        "znsac-hopper-medium-v5": {}, "znsac-walker2d-medium-expert-v5": {"arithmetic": "portable"},
        "znsac-halfcheetah-medium-replay-v5": {}}}))
    monkeypatch.setattr(book, "MANIFEST", manifest)
    p = book.study_progress(tmp_path / "results")
    assert p["grid"].tolist()[:3] == ["table1", "table1", "ablation"] and p["grid"].tolist()[5] == "rho_expert"
    left, native = p["CPU-hours left (estimate)"].tolist(), p["of them on native datasets"].tolist()
    # Table 1's and the baselines' 20 datasets have the same runs each
    assert native[0] == pytest.approx(left[0] / 20) and native[1] == pytest.approx(left[1] / 20)
    # the ablation runs the same 12 runs on each of its three datasets, of which only hopper-medium is native
    assert native[2] == pytest.approx(left[2] / 3) and native[2] > 0
    assert native[5] == 0 < left[5]  # halfcheetah-expert: not in this manifest, made portable


def test_fixed_temperature_runs_stay_out_of_the_study_unless_asked_for(tmp_path):
    auto = fake_run(tmp_path / "table1", "znsac_bc", "hopper-medium", 0, 1000, [10.0, 10.0])
    fixed = fake_run(tmp_path / "alpha_fixed", "znsac_bc", "hopper-medium", 0, 1000, [30.0, 30.0])
    cfg = json.loads((fixed / results.CONFIG_FILE).read_text())
    cfg["config"].update(auto_alpha=False, alpha_init=0.2)
    results.atomic_write_json(fixed / results.CONFIG_FILE, cfg)
    variant = [("znsac_bc", "zscore")]
    assert [r.path for r in book.find_study_runs(tmp_path, variant)] == [auto]
    asked = book.find_study_runs(tmp_path, variant, settings={"auto_alpha": False, "alpha_init": 0.2})
    assert [r.path for r in asked] == [fixed]


def test_side_grid_runs_stay_out_of_the_study_and_other_protocols_do_not(tmp_path):
    """A run at a value a side grid fixes (ant_falls' 20 evaluation episodes) is that study's, read only when asked
    for; a run of one's own protocol (2 episodes, as the smoke budget's) is read as it is."""
    from znsac import sweep

    assert book.side_study_values() == {"auto_alpha": {False}, "alpha_init": {sweep.FIXED_ALPHA},
                                        "eval_episodes": {sweep.ANT_FALLS_EPISODES}}
    table1 = fake_run(tmp_path / "table1", "td3_bc", "ant-expert", 0, 1000, [40.0, 40.0])
    falls = fake_run(tmp_path / "ant_falls", "td3_bc", "ant-expert", 1, 1000, [41.0, 41.0],
                     settings={"eval_episodes": sweep.ANT_FALLS_EPISODES})
    own = fake_run(tmp_path / "mine", "td3_bc", "ant-expert", 2, 1000, [42.0, 42.0], settings={"eval_episodes": 2})
    variant = [("td3_bc", "mean_abs")]
    assert sorted(r.path for r in book.find_study_runs(tmp_path, variant)) == sorted([table1, own])
    asked = book.find_study_runs(tmp_path, variant, settings={"eval_episodes": sweep.ANT_FALLS_EPISODES})
    assert [r.path for r in asked] == [falls]

def test_precision_comparison_and_bf16_kept_out_of_the_study(tmp_path):
    for seed, s32, s16 in ((0, 50.0, 52.0), (1, 60.0, 58.0), (2, 40.0, 47.0)):
        fake_run(tmp_path / "fp32", "td3_bc", "hopper-medium", seed, 1000, [s32, s32])
        run = fake_run(tmp_path / "bf16", "td3_bc", "hopper-medium", seed, 1000, [s16, s16])
        cfg = json.loads((run / results.CONFIG_FILE).read_text())
        cfg["config"]["precision"] = "bf16"
        results.atomic_write_json(run / results.CONFIG_FILE, cfg)
    study = book.find_study_runs(tmp_path, [("td3_bc", "mean_abs")])
    assert len(study) == 3 and {r.config.get("precision", "fp32") for r in study} == {"fp32"}
    (row,) = book.precision_comparison(tmp_path).to_dict("records")
    assert row["fp32 seeds"] == row["bf16 seeds"] == 3
    assert row["fp32 mean"] == pytest.approx(50.0) and row["bf16 mean"] == pytest.approx(157 / 3)
    assert (row["fp32 min"], row["fp32 max"]) == (40.0, 60.0) and row["inside fp32 range"]
    assert book.precision_comparison(tmp_path / "fp32").empty
    t = book.compute_table(book.all_records(tmp_path)[1])
    assert sorted(t["precision"]) == ["bf16", "fp32"] and t["runs"].tolist() == [3, 3]


def _bf16_side_by_side(root, algo, bf16_scores=(50.0, 50.0, 50.0)):
    """fp32 runs at 40 / 50 / 60 and bf16 twins at ``bf16_scores`` on each dataset of bf16_check."""
    from znsac import sweep

    for d, s16 in zip(sweep.GRIDS["bf16_check"].datasets, bf16_scores, strict=True):
        for seed, s32 in enumerate((40.0, 50.0, 60.0)):
            fake_run(root / "table1", algo, d, seed, 1000, [s32, s32])
            fake_run(root / "bf16_check", algo, d, seed, 1000, [s16, s16], precision="bf16")


def test_study_reads_bf16_runs_only_of_algorithms_that_passed_and_only_where_fp32_is_missing(tmp_path):
    _bf16_side_by_side(tmp_path, "td3_bc")
    assert book.bf16_passed(tmp_path) == {"td3_bc"}
    new16 = fake_run(tmp_path / "table1_bf16", "td3_bc", "hopper-expert", 0, 1000, [90.0, 90.0], precision="bf16")
    fake_run(tmp_path / "table1_bf16", "sac_bc", "hopper-expert", 0, 1000, [80.0, 80.0], precision="bf16")
    fake_run(tmp_path / "table1", "td3_bc", "walker2d-expert", 0, 1000, [70.0, 70.0])
    fake_run(tmp_path / "table1_bf16", "td3_bc", "walker2d-expert", 0, 1000, [10.0, 10.0], precision="bf16")
    variants = [("td3_bc", "mean_abs"), ("sac_bc", "mean_abs")]
    study = book.find_study_runs(tmp_path, variants)
    bf16 = [r for r in study if book.run_precision(r) == "bf16"]
    # the check's twins stay out (their fp32 runs exist), SAC-BC's bf16 run too (no side-by-side),
    # and on walker2d-expert the fp32 run stands, not its bf16 twin
    assert [str(r.path) for r in bf16] == [str(new16)]
    assert len(study) == 9 + 1 + 1
    runs = book.Runs("study", study)
    assert runs.describe().endswith("; precision: 10 fp32, 1 in bf16 autocast (TD3-BC: bf16 passed its "
                                    "side-by-side with fp32)")
    assert "precision" not in book.Runs("study", [r for r in study if r not in bf16]).describe()
    assert len(book.find_study_runs(tmp_path, variants, precision="fp32")) == 10
    assert len(book.find_study_runs(tmp_path, variants, precision=None)) == 9 + 9 + 2 + 2
    with pytest.raises(ConfigError, match="precision: 'fp16' is not one of study, fp32, bf16 or None"):
        book.find_study_runs(tmp_path, variants, precision="fp16")


def test_a_side_by_side_still_training_decides_nothing(tmp_path):
    _bf16_side_by_side(tmp_path, "td3_bc")
    shutil.rmtree(next((tmp_path / "bf16_check").glob("td3_bc__walker2d-medium-expert__*seed2*")))
    cmp = book.precision_comparison(tmp_path)
    assert sorted(cmp["bf16 seeds"]) == [2, 3, 3] and cmp["inside fp32 range"].all()
    assert book.precision_decision(cmp, "td3_bc") == (
        "undecided", "not decided yet for TD3-BC: the 2 rows with runs lie inside the fp32 range; 1 of the grid's "
                     "3 datasets not compared yet (each of the 3 seeds needs its fp32 and its bf16 run)")
    assert book.bf16_passed(tmp_path) == set()


def test_a_bf16_row_outside_the_fp32_range_keeps_that_algorithm_in_fp32(tmp_path):
    _bf16_side_by_side(tmp_path, "td3_bc", bf16_scores=(50.0, 61.0, 50.0))
    fake_run(tmp_path / "table1_bf16", "td3_bc", "hopper-expert", 0, 1000, [90.0, 90.0], precision="bf16")
    assert book.bf16_passed(tmp_path) == set()
    assert book.precision_decision(book.precision_comparison(tmp_path), "td3_bc")[0] == "fails"
    study = book.find_study_runs(tmp_path, [("td3_bc", "mean_abs")])
    assert len(study) == 9 and {book.run_precision(r) for r in study} == {"fp32"}


def test_study_progress_costs_the_runs_left_on_one_cpu_and_each_cpu_apart(tmp_path):
    """Two CPUs timed TD3-BC at 0.002 and 0.006 core-s a step: the progress table is at the one timed most, and each
    CPU's row costs the same runs left at its own speed (a pooled median would move with whichever ran last)."""
    from znsac import sweep

    for seed, cpu, rate in ((0, "A", 0.002), (1, "A", 0.002), (2, "B", 0.006)):
        (spec,) = sweep.expand("table1", "reduced", tmp_path, datasets="hopper-medium", algos="td3_bc", seeds=str(seed))
        spec.out.mkdir(parents=True)
        results.atomic_write_json(spec.out / results.CONFIG_FILE, {"config": spec.config.to_dict(), "meta": {}})
        results.atomic_write_json(spec.out / results.DONE_FILE, {"status": "done", "steps": spec.config.steps})
        (spec.out / sweep.ATTEMPTS_FILE).write_text(json.dumps(
            {"event": "end", "status": "done", "core_s_per_step": rate, "steps_trained": 100_000, "cpu": cpu,
             "group_size": 1, "time": f"2026-12-0{seed + 1}T00:00:00+0000"}) + "\n")
    assert sweep.timed_cpus(tmp_path) == {"A": 2, "B": 1} and book.reference_cpu(tmp_path) == "A"
    col = "CPU-hours left (estimate)"
    default, on_a, on_b = (book.study_progress(tmp_path, cpu=c) for c in (None, "A", "B"))
    assert default.attrs["cpu"] == "A" and default[col].tolist() == on_a[col].tolist()
    # Table 1's 57 TD3-BC runs left cost 0.004 core-s a step more on B; its SAC-BC and ZNSAC-BC runs the same
    step_s = 100_000 / 3600
    assert on_b[col][0] - on_a[col][0] == pytest.approx(57 * 0.004 * step_s)
    assert sweep.measured_rates_by_cpu(tmp_path) == {c: sweep.measured_rates(tmp_path, cpu=c) for c in "AB"}
    by_cpu = book.hours_left_by_cpu(tmp_path).set_index("CPU")
    assert by_cpu["attempts timed"].to_dict() == {"A": 2, "B": 1}
    assert by_cpu.loc["A", col] == pytest.approx(on_a[col].sum()) and by_cpu.loc["B", col] == pytest.approx(on_b[col].sum())
    assert book.reference_cpu(tmp_path / "none") is None and book.hours_left_by_cpu(tmp_path / "none").empty


def test_study_progress_counts_bf16_twins_of_algorithms_that_passed(tmp_path):
    from znsac import sweep

    _bf16_side_by_side(tmp_path, "td3_bc")
    assert book.bf16_passed(tmp_path) == {"td3_bc"}
    for algo in ("td3_bc", "bcq"):  # BCQ has no side-by-side here: its bf16 run is not counted
        (spec,) = sweep.expand("table1_bf16", "reduced", tmp_path, datasets="hopper-expert", algos=algo, seeds="0")
        spec.out.mkdir(parents=True)
        results.atomic_write_json(spec.out / results.CONFIG_FILE, {"config": spec.config.to_dict(), "meta": {}})
        results.atomic_write_json(spec.out / results.DONE_FILE, {"status": "done", "steps": spec.config.steps})
    p = book.study_progress(tmp_path).set_index("grid", append=True)
    assert p["finished"].tolist()[:2] == [1, 0] and p["of them bf16"].tolist()[:2] == [1, 0]
    # the runs left of a passed algorithm are costed at its bf16 speed, the others at theirs (fp32)
    for precision, rate in (("fp32", 0.004), ("bf16", 0.001)):
        grid = "table1" if precision == "fp32" else "bf16_check"
        (run,) = (tmp_path / grid).glob("td3_bc__hopper-medium__*seed0__*")
        (run / sweep.ATTEMPTS_FILE).write_text(json.dumps(
            {"event": "end", "status": "done", "core_s_per_step": rate, "steps_trained": 100_000}) + "\n")
    left = book.study_progress(tmp_path)["CPU-hours left (estimate)"].tolist()
    per_run = {a: sweep.DEFAULT_CORE_S_PER_STEP[a] * 100_000 / 3600 for a in ("sac_bc", "znsac_bc")}
    # 59 TD3-BC runs left (the side-by-side's fake runs lie outside the sweep's directories; one twin is made)
    assert left[0] == pytest.approx(59 * 0.001 * 100_000 / 3600 + 60 * per_run["sac_bc"] + 60 * per_run["znsac_bc"])


def test_study_pages_state_the_budget_beside_the_papers(tmp_path):
    run = fake_run(tmp_path, "td3_bc", "hopper-medium", 0, 100_000, [1.0, 2.0])
    runs = book.Runs("study", [results.read_run(run)])
    assert "budgets: 100,000 steps (the paper: 1,000,000)" in runs.describe()
    assert "budgets 100k steps, the paper's 1M" in book.source_text(runs)
    assert "the paper: 1,000,000" in book.banner_html(runs)


def test_a_misspelled_dataset_is_an_error_not_a_smoke_set(tmp_path):
    with pytest.raises(ConfigError, match="dataset: dataset name 'hoppr-medium': unknown env 'hoppr'"):
        book.get_runs([("td3_bc", "mean_abs")], dataset=["hopper-medium", "hoppr-medium"], rhos=[2.5],
                      results_dir=str(tmp_path))


def test_precision_verdict_waits_for_every_dataset_of_the_grid_algorithm_by_algorithm():
    from znsac import sweep

    grid = sweep.GRIDS["bf16_check"]
    assert "bcq" in grid.algos
    datasets = [book.canonical_dataset(d) for d in grid.datasets]
    rows = pd.DataFrame([{"algorithm": book.ALGO_LABELS[a], "dataset": d, "inside fp32 range": True}
                         for a in grid.algos for d in datasets])
    bcq = rows["algorithm"] == "BCQ"
    assert book.precision_verdict(rows, "bcq") == "every row inside the fp32 range: bf16 passes for BCQ on these runs"
    first = rows[bcq].iloc[:1]
    assert book.precision_verdict(first, "bcq").startswith("not decided yet for BCQ: the 1 rows with runs lie inside")
    assert f"{len(datasets) - 1} of the grid's {len(datasets)} datasets" in book.precision_verdict(first, "bcq")
    # One algorithm's row outside the range fails that algorithm only.
    td3_out = rows.assign(**{"inside fp32 range": ~(rows["algorithm"] == "TD3-BC") | (rows.index > 0)})
    assert book.precision_verdict(td3_out, "td3_bc") == (f"1 of {len(datasets)} rows outside the fp32 range: "
                                                         "bf16 does not pass for TD3-BC")
    assert book.precision_verdict(td3_out, "bcq").startswith("every row inside the fp32 range")
    assert book.precision_verdict(rows.iloc[:0], "znsac_bc") == (
        "not decided yet for ZNSAC-BC: no bf16 runs beside their fp32 twins yet, on any of the grid's 3 datasets")
    assert set(grid.algos) == set(book.offline_algos())
    with pytest.raises(ConfigError, match="algo: 'sac' is not in the bf16_check grid"):
        book.precision_verdict(rows, "sac")
