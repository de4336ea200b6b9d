"""study/pipeline.py's queue: the order it runs lines in, what it skips and when it stops (all I/O faked)."""

import importlib.util
import shutil
from pathlib import Path

import pytest

from znsac import generate, sweep, train

REPO = Path(__file__).resolve().parents[1]
SPEC = importlib.util.spec_from_file_location("study_pipeline", REPO / "study" / "pipeline.py")


@pytest.fixture
def pipeline(monkeypatch, tmp_path):
    mod = importlib.util.module_from_spec(SPEC)
    SPEC.loader.exec_module(mod)
    monkeypatch.setattr(mod, "CLAIMS_DIR", tmp_path / "claims")  # not the repository's: a data job may hold those
    monkeypatch.setattr(mod, "say", lambda msg: None)
    monkeypatch.setattr(train, "native_bf16", lambda device="cpu", cpuinfo=None: True)  # whatever this CPU is
    monkeypatch.setattr(mod, "mkl_intel_path", lambda cpuinfo=None, lib_dir=None: None)  # nothing built or preloaded
    monkeypatch.setattr(generate, "refused_here", lambda manifest=None: [])  # whatever this CPU refused before
    monkeypatch.setattr(generate, "reproduced_here", lambda manifest=None: [])  # and re-made: the file's order
    return mod


def fake_study(mod, monkeypatch, made: dict[str, bool], left: dict[tuple, int], train=None):
    """Datasets made or not; runs left per (grid, dataset); a sweep finishes its line's runs unless
    ``train`` says otherwise. Returns the list of sweeps called and the sleeps."""
    calls, sleeps = [], []

    def made_and_missing(grid, patterns):
        names = [n for n in made if any(n.startswith(p.rstrip("*")) for p in patterns.split(","))]
        return [n for n in names if made[n]], [n for n in names if not made[n]]

    def left_by_dataset(grid, datasets, algos):
        return {d: left.get((grid, d), 0) for d in datasets}

    def call(cmd, **kw):
        grid, datasets = cmd[2], cmd[cmd.index("--datasets") + 1].split(",")
        calls.append((grid, tuple(datasets)))
        for d in datasets:
            left[(grid, d)] = train(grid, d) if train else 0
        return 0

    def sleep(s):
        sleeps.append(s)
        if len(sleeps) > 1:  # the data job made everything while the queue waited
            for n in made:
                made[n] = True

    monkeypatch.setattr(mod, "_made_and_missing", made_and_missing)
    monkeypatch.setattr(mod, "_left_by_dataset", left_by_dataset)  # (``_runs_left`` sums it)
    monkeypatch.setattr(mod.subprocess, "call", call)
    monkeypatch.setattr(mod.time, "sleep", sleep)
    return calls, sleeps


def fake_table1_data(mod, monkeypatch, made: dict[str, bool], left: dict[tuple, int]) -> list[str]:
    """Beside ``fake_study``, for a queue that makes data: the queue needs the datasets with ``table1`` runs left,
    those not ``made`` are to make, and ``generate.make_dataset`` makes one. Returns the list of names made."""
    tries = []
    monkeypatch.setattr(mod, "queue_datasets", lambda path, native: [n for n in made if left[("table1", n)]])
    monkeypatch.setattr(mod, "_not_made", lambda names: [n for n in names if not made[n]])
    monkeypatch.setattr(generate, "make_dataset", lambda name, progress: (
        tries.append(name), made.__setitem__(name.removeprefix("znsac-").removesuffix("-v5"), True)))
    return tries


def test_queue_runs_lines_in_order_on_made_datasets_and_waits_for_the_rest(pipeline, monkeypatch, tmp_path):
    q = tmp_path / "queue.txt"
    q.write_text("# comment\ntable1 hopper-medium td3_bc\nbf16_check walker2d-medium\ntable1 hopper-* td3_bc,sac_bc\n")
    made = {"hopper-medium": True, "hopper-random": True, "walker2d-medium": False}
    left = {("table1", "hopper-medium"): 3, ("table1", "hopper-random"): 3, ("bf16_check", "walker2d-medium"): 6}
    calls, sleeps = fake_study(pipeline, monkeypatch, made, left)
    pipeline.queue(q)
    # the walker2d line waits; the hopper-* line runs on what is made; once walker2d is made it runs too
    assert calls == [("table1", ("hopper-medium",)), ("table1", ("hopper-medium", "hopper-random")),
                     ("bf16_check", ("walker2d-medium",))]  # a line names all its made datasets; the sweep skips done runs
    assert len(sleeps) == 2


def test_without_native_bf16_twin_lines_run_their_fp32_grid_and_bf16_check_lines_are_skipped(pipeline, monkeypatch,
                                                                                             tmp_path):
    """On a CPU that emulates bf16 (slower than fp32 there) the queue trains no bf16 run."""
    q = tmp_path / "queue.txt"
    q.write_text("bf16_check hopper-medium td3_bc\ntable1_bf16 hopper-medium sac_bc\nrho_sweep_bf16 hopper-medium sac_bc\n"
                 "table1 hopper-random td3_bc\n")
    made = {"hopper-medium": True, "hopper-random": True}
    left = {("bf16_check", "hopper-medium"): 3, ("table1", "hopper-medium"): 3, ("rho_sweep", "hopper-medium"): 5,
            ("table1", "hopper-random"): 3}
    calls, sleeps = fake_study(pipeline, monkeypatch, made, left)
    monkeypatch.setattr(train, "native_bf16", lambda device="cpu", cpuinfo=None: False)
    said = []
    monkeypatch.setattr(pipeline, "say", said.append)
    pipeline.queue(q)
    assert calls == [("table1", ("hopper-medium",)), ("rho_sweep", ("hopper-medium",)), ("table1", ("hopper-random",))]
    assert left[("bf16_check", "hopper-medium")] == 3 and sleeps == []
    assert "no native bf16" in said[0] and said[-1] == "queue done: no line has runs left"
    # with native bf16 every grid is its own
    assert [pipeline.grid_here(g, True) for g in ("bf16_check", "table1_bf16", "table1")] == [
        "bf16_check", "table1_bf16", "table1"]
    assert [pipeline.grid_here(g, False) for g in sorted(sweep.BF16_TWIN_GRIDS)] == sorted(sweep.BF16_TWINS)


def test_the_data_job_makes_the_queues_datasets_in_its_order_and_none_without_runs_left(pipeline, monkeypatch,
                                                                                          tmp_path):
    q = tmp_path / "queue.txt"
    q.write_text("table1 hopper-medium td3_bc\nbf16_check walker2d-medium-expert td3_bc\ntable1_bf16 hopper-* sac_bc\n"
                 "table1 walker2d-medium-expert,hopper-expert td3_bc\n")
    left = {("table1", "hopper-medium"): 1, ("bf16_check", "walker2d-medium-expert"): 3,
            ("table1", "hopper-expert"): 2, ("table1", "hopper-random"): 3, ("table1_bf16", "hopper-random"): 3,
            ("table1", "hopper-medium-expert"): 1, ("table1", "walker2d-medium-expert"): 0}

    def left_by_dataset(grid, datasets, algos):
        return {d: left.get((grid, d), 0) for d in datasets}

    monkeypatch.setattr(pipeline, "_left_by_dataset", left_by_dataset)
    # a line's datasets in its grid's order (table1's: random, medium, medium-replay, medium-expert, expert)
    assert pipeline.queue_datasets(q, native_bf16=False) == ["hopper-medium", "hopper-random",
                                                             "hopper-medium-expert", "hopper-expert"]
    assert pipeline.queue_datasets(q, native_bf16=True) == ["hopper-medium", "walker2d-medium-expert",
                                                            "hopper-random", "hopper-expert"]  # table1_bf16's own

    from znsac import generate

    made = []
    monkeypatch.setattr(generate, "make_dataset", lambda name, progress, _cache: made.append((name, _cache)))
    monkeypatch.setattr(pipeline, "_not_made", lambda names: [n for n in names if n != "hopper-random"])
    monkeypatch.setattr(train, "native_bf16", lambda device="cpu", cpuinfo=None: False)
    pipeline.data_for_queue(q)
    assert [n for n, _ in made] == ["znsac-hopper-medium-v5", "znsac-hopper-medium-expert-v5",
                                    "znsac-hopper-expert-v5"]  # hopper-random is made already
    assert made[0][1] is made[1][1] is made[2][1]  # one task's rollouts, kept for its medium-expert


def test_the_data_job_begins_no_dataset_after_the_deadline(pipeline, monkeypatch, tmp_path):
    from znsac import generate

    clock = [1_000_000.0]
    made = []

    def make(name, progress, _cache):  # each dataset takes 40 minutes
        made.append(name)
        clock[0] += 2400

    monkeypatch.setattr(pipeline, "queue_datasets", lambda path, native: ["hopper-medium", "hopper-random",
                                                                          "walker2d-medium"])
    monkeypatch.setattr(pipeline, "_not_made", lambda names: names)
    monkeypatch.setattr(pipeline, "ready_core_s", lambda path, native, rates=None: 0.0)  # no work ready: only the clock stops it
    monkeypatch.setattr(generate, "make_dataset", make)
    monkeypatch.setattr(pipeline.time, "time", lambda: clock[0])
    said = []
    monkeypatch.setattr(pipeline, "say", said.append)
    assert pipeline.data_for_queue(tmp_path / "queue.txt", until=clock[0] + 3600) == "late"
    assert made == ["znsac-hopper-medium-v5", "znsac-hopper-random-v5"]  # the second began before the hour was up
    assert said[-1] == "data stopped: past ZNSAC_UNTIL, 1 datasets not made"


def test_with_a_deadline_the_data_job_pauses_once_the_made_datasets_hold_the_sessions_work(pipeline, monkeypatch,
                                                                                             tmp_path):
    """Two cores and two hours, each dataset 30 minutes to make: 2.5 core-hours of runs on the first
    dataset (less than the 3 left to the two cores then), 1.5 more on the second (4 > 2), so the third is
    not made."""
    from znsac import generate

    clock = [1_000_000.0]
    made = []
    work = {"hopper-medium": 2.5 * 3600, "hopper-random": 1.5 * 3600, "walker2d-medium": 3600}

    def make(name, progress, _cache):
        made.append(name.removeprefix("znsac-").removesuffix("-v5"))
        clock[0] += 1800

    monkeypatch.setattr(pipeline, "queue_datasets", lambda path, native: list(work))
    monkeypatch.setattr(pipeline, "_not_made", lambda names: [n for n in names if n not in made])
    monkeypatch.setattr(pipeline, "ready_core_s", lambda path, native, rates=None: sum(work[n] for n in made))
    monkeypatch.setattr(generate, "make_dataset", make)
    monkeypatch.setattr(pipeline.time, "time", lambda: clock[0])
    said = []
    monkeypatch.setattr(pipeline, "say", said.append)
    assert pipeline.data_for_queue(tmp_path / "q.txt", until=clock[0] + 2 * 3600, cores=2) == "paused"
    assert made == ["hopper-medium", "hopper-random"]
    assert said[-1] == ("data paused: the datasets made hold 4.0 core-hours of runs, more than 2 cores have "
                        "before ZNSAC_UNTIL (2.0); 1 not made")
    made.clear()
    assert pipeline.data_for_queue(tmp_path / "q.txt", cores=2) == "made"  # no deadline: everything
    assert made == list(work)


def test_ready_work_counts_the_lines_up_to_the_first_that_waits_for_a_dataset(pipeline, monkeypatch, tmp_path):
    monkeypatch.setattr(pipeline, "REPO", tmp_path)  # no run finished: every run of a made dataset is left
    monkeypatch.setattr(pipeline, "_not_made", lambda names: [n for n in names if n != "hopper-medium"])
    q = tmp_path / "queue.txt"
    q.write_text("table1 hopper-medium td3_bc\nrho_sweep hopper-medium sac_bc\ntable1 hopper-medium td3_bc\n"
                 "table1 hopper-medium,hopper-random sac_bc\nablation hopper-medium\n")
    key = lambda algo: (algo, 256, 2, 256, "fp32", None, None)  # noqa: E731  (the pooled key: sweep._rate_key)
    rates = {key("td3_bc"): 0.01, key("sac_bc"): 0.02}
    # table1 td3_bc: 3 runs x 100k x 0.01; rho_sweep's mean-abs arm: 5 rhos x 3 seeds x 100k x 0.02; the
    # repeated line adds nothing; the hopper-random line waits, and its hopper-medium runs count (3 x 2,000 s);
    # the ablation line after it does not
    assert pipeline.ready_core_s(q, native_bf16=True, rates=rates) == pytest.approx(3_000 + 30_000 + 6_000)
    q.write_text("ablation hopper-medium td3_bc\n")  # nothing waits: every line counts
    assert pipeline.ready_core_s(q, native_bf16=True, rates=rates) == pytest.approx(2 * 3 * 1_000)
    # a line that waits only for datasets this machine does not make (hopper-expert) holds up nothing
    q.write_text("table1 hopper-medium,hopper-expert td3_bc\nablation hopper-medium td3_bc\n")
    assert pipeline.ready_core_s(q, native_bf16=True, rates=rates) == pytest.approx(3_000)
    pipeline._refused.add("native")  # hopper-expert: made, in the committed manifest, in the native arithmetic
    assert pipeline.ready_core_s(q, native_bf16=True, rates=rates) == pytest.approx(3_000 + 2 * 3 * 1_000)


def test_two_data_jobs_split_the_datasets_and_a_task_s_sampled_kinds_stay_with_one(pipeline, monkeypatch, tmp_path):
    """On a fresh machine each core's ``queue --data-first`` makes datasets: each claims what it makes (a lock
    file), and a task's medium, expert and medium-expert go to one job, which keeps their rollouts."""
    todo = ["hopper-medium", "walker2d-medium-expert", "hopper-random", "hopper-medium-expert", "walker2d-medium"]
    made, seen, caches = set(), [], []
    monkeypatch.setattr(pipeline, "queue_datasets", lambda path, native: todo)
    monkeypatch.setattr(pipeline, "_not_made", lambda names: [n for n in names if n not in made])

    def make(name, progress, _cache):
        name = name.removeprefix("znsac-").removesuffix("-v5")
        # what the other job could claim while this one makes ``name``
        seen.append((name, {k: pipeline._claim(k) is None for k in ("hopper-sampled", "walker2d-sampled")}))
        caches.append(_cache)
        made.add(name)

    monkeypatch.setattr(generate, "make_dataset", make)
    said = []
    monkeypatch.setattr(pipeline, "say", said.append)
    other = pipeline._claim("hopper-sampled")  # the other job is making hopper-medium
    assert other is not None and pipeline._claim("hopper-sampled") is None
    assert pipeline.data_for_queue(tmp_path / "q.txt") == "made"
    assert [n for n, _ in seen] == ["walker2d-medium-expert", "hopper-random", "walker2d-medium"]
    # walker2d's claim is held from its medium-expert to its medium (their rollouts are shared), then let go
    assert [held for _, held in seen] == [{"hopper-sampled": True, "walker2d-sampled": True}] * 3
    assert caches[0] is caches[2] and pipeline._claim("walker2d-sampled") is not None
    assert said[-1] == "the queue's datasets are made; another data job has hopper-medium, hopper-medium-expert"
    # that job makes hopper-medium; once it lets go, this job makes what is left of hopper's, not hopper-medium again
    made.add("hopper-medium")
    other.close()
    seen.clear()
    assert pipeline.data_for_queue(tmp_path / "q.txt") == "made"
    assert [n for n, _ in seen] == ["hopper-medium-expert"]
    # a dataset made by the other job after this one read its list is not made again
    made.clear()
    monkeypatch.setattr(generate, "make_dataset", lambda name, progress, _cache: (
        seen.append(name), made.update({"walker2d-medium-expert", "walker2d-medium"})))
    seen.clear()
    pipeline.data_for_queue(tmp_path / "q.txt")
    assert seen == ["znsac-hopper-medium-v5", "znsac-hopper-random-v5", "znsac-hopper-medium-expert-v5"]


def test_a_data_job_learns_what_the_other_was_refused_before_its_next_dataset(pipeline, monkeypatch, tmp_path):
    """The other job's refusal record (written before ``make_dataset`` refuses) is read before each dataset."""
    records = []
    monkeypatch.setattr(generate, "refused_here", lambda manifest=None: list(records))
    monkeypatch.setattr(generate, "dataset_arithmetic", lambda name: "native")
    tries = []

    def make(name, progress, _cache=None):
        tries.append(name.removeprefix("znsac-").removesuffix("-v5"))
        if tries[-1] == "hopper-random":  # meanwhile the other job was refused walker2d-medium
            records.append({"dataset": "znsac-walker2d-medium-v5", "path": str(tmp_path / "r.json")})

    monkeypatch.setattr(generate, "make_dataset", make)
    monkeypatch.setattr(pipeline, "queue_datasets",
                        lambda path, native: ["hopper-random", "hopper-medium", "walker2d-random"])
    monkeypatch.setattr(pipeline, "_not_made", lambda names: [n for n in names if n not in tries])
    assert pipeline.data_for_queue(tmp_path / "q.txt") == "made"
    assert tries == ["hopper-random", "walker2d-random"]


def test_a_queue_that_makes_data_leaves_what_another_data_job_holds(pipeline, monkeypatch, tmp_path):
    q = tmp_path / "queue.txt"
    q.write_text("table1 hopper-medium td3_bc\ntable1 walker2d-random td3_bc\n")
    made = {"hopper-medium": False, "walker2d-random": False}
    left = {("table1", "hopper-medium"): 3, ("table1", "walker2d-random"): 3}
    calls, sleeps = fake_study(pipeline, monkeypatch, made, left)
    tries = fake_table1_data(pipeline, monkeypatch, made, left)
    other = pipeline._claim("hopper-sampled")
    pipeline.queue(q, make_data=True)
    # it made walker2d-random and trained on it; hopper-medium it waited for (the fake sleep makes it, then it ran)
    assert tries == ["znsac-walker2d-random-v5"]
    assert calls == [("table1", ("walker2d-random",)), ("table1", ("hopper-medium",))] and len(sleeps) == 2
    other.close()


def test_a_queue_that_makes_data_makes_the_next_dataset_rather_than_wait(pipeline, monkeypatch, tmp_path):
    q = tmp_path / "queue.txt"
    q.write_text("table1 hopper-medium td3_bc\ntable1 walker2d-medium td3_bc\n")
    made = {"hopper-medium": True, "walker2d-medium": False}
    left = {("table1", "hopper-medium"): 3, ("table1", "walker2d-medium"): 3}
    calls, sleeps = fake_study(pipeline, monkeypatch, made, left)
    tries = fake_table1_data(pipeline, monkeypatch, made, left)
    pipeline.queue(q, make_data=True)
    assert calls == [("table1", ("hopper-medium",)), ("table1", ("walker2d-medium",))] and sleeps == []
    assert tries == ["znsac-walker2d-medium-v5"]


def test_a_queue_does_not_wait_for_a_dataset_whose_runs_are_all_finished(pipeline, monkeypatch, tmp_path):
    """Session 44's fresh Zen 3: once its runs that fit were done, the queue waited (till ZNSAC_UNTIL) for the
    datasets of lines finished long before (hopper-medium's), which no data job had reason to make."""
    q = tmp_path / "queue.txt"
    q.write_text("table1 hopper-medium td3_bc\ntable1 walker2d-random td3_bc\n")
    made = {"hopper-medium": False, "walker2d-random": True}
    left = {("table1", "hopper-medium"): 0, ("table1", "walker2d-random"): 3}
    calls, sleeps = fake_study(pipeline, monkeypatch, made, left)
    said = []
    monkeypatch.setattr(pipeline, "say", said.append)
    pipeline.queue(q)
    assert calls == [("table1", ("walker2d-random",))] and sleeps == []
    assert said[-1] == "queue done: no line has runs left"
    # with a run left on hopper-medium, the queue waits for it (the fake sleep makes it), then trains it
    left[("table1", "hopper-medium")] = 3
    pipeline.queue(q)
    assert len(sleeps) == 2 and calls[1:] == [("table1", ("hopper-medium",))]


def test_a_queue_whose_lines_wait_only_for_datasets_refused_here_ends_rather_than_idle(pipeline, monkeypatch,
                                                                                      tmp_path):
    """Session 33's AMD EPYC: once its lines on made datasets were done, the queue polled for the native
    walker2d-medium, which no data job there makes, and held a core idle; a dataset still makeable is waited for."""
    q = tmp_path / "queue.txt"
    q.write_text("table1 walker2d-medium td3_bc\ntable1 hopper-medium td3_bc\n")
    made = {"walker2d-medium": False, "hopper-medium": True}
    left = {("table1", "walker2d-medium"): 3, ("table1", "hopper-medium"): 3, ("table1", "hopper-random"): 3}
    calls, sleeps = fake_study(pipeline, monkeypatch, made, left)
    monkeypatch.setattr(generate, "refused_here", lambda manifest=None: [{"dataset": "znsac-walker2d-expert-v5",
                                                                          "path": str(tmp_path / "x.json")}])
    monkeypatch.setattr(generate, "dataset_arithmetic", lambda name: "native")
    said = []
    monkeypatch.setattr(pipeline, "say", said.append)
    pipeline.queue(q)
    assert calls == [("table1", ("hopper-medium",))] and sleeps == []
    assert said[-1] == ("queue done: the lines with runs left wait only for datasets this machine does not make "
                        "(walker2d-medium; see the data chapter)")
    # a line that also waits for hopper-random, which this machine makes: the queue waits, then runs both
    q.write_text("table1 walker2d-medium td3_bc\ntable1 hopper-* td3_bc\n")
    made["hopper-random"] = False
    pipeline.queue(q)
    assert len(sleeps) == 2 and calls[1:] == [("table1", ("walker2d-medium",)), ("table1", ("hopper-medium", "hopper-random"))]


def test_a_machine_that_refused_a_native_sampled_dataset_before_does_not_try_one_again(pipeline, monkeypatch, tmp_path):
    """A committed reproduction record of a refusal on a machine like this one (``generate.refused_here``) stands
    for the first try: a fresh AMD EPYC spent 7 minutes on the native hopper-medium each session to learn it."""
    where = REPO / "data" / "reproductions" / "znsac-walker2d-expert-v5" / "x.json"
    monkeypatch.setattr(generate, "refused_here", lambda manifest=None: [{"dataset": "znsac-walker2d-expert-v5",
                                                                          "path": str(where)}])
    monkeypatch.setattr(generate, "dataset_arithmetic", lambda name: "portable" if name == "ant-medium" else "native")
    tries = []
    monkeypatch.setattr(generate, "make_dataset", lambda name, progress, _cache=None: tries.append(name))
    monkeypatch.setattr(pipeline, "queue_datasets",
                        lambda path, native: ["hopper-medium", "hopper-random", "walker2d-medium-expert", "ant-medium"])
    monkeypatch.setattr(pipeline, "_not_made", lambda names: list(names))
    said = []
    monkeypatch.setattr(pipeline, "say", said.append)
    assert pipeline.data_for_queue(tmp_path / "q.txt") == "made"
    assert tries == ["znsac-hopper-random-v5", "znsac-ant-medium-v5"]
    assert ("walker2d-expert was refused on a machine like this one before (data/reproductions/znsac-walker2d-expert-v5"
            "/x.json): no dataset sampled from a policy in the native arithmetic is made here") in said


def test_a_machine_that_does_not_reproduce_the_native_sampled_datasets_makes_the_others(
        pipeline, monkeypatch, tmp_path):
    """Session 10's AMD EPYC: its policy forward pass draws other actions in the native arithmetic, so medium,
    expert and medium-expert made in it are refused; random and medium-replay take none, and the portable
    arithmetic draws the same everywhere: those are made."""
    from znsac import generate
    from znsac.errors import OtherDrawError

    tries, made = [], []
    portable = {"ant-medium", "ant-expert"}
    monkeypatch.setattr(generate, "dataset_arithmetic",
                        lambda name: "portable" if name in portable else "native")

    def make(name, progress, _cache=None):
        tries.append(name.removeprefix("znsac-").removesuffix("-v5"))
        if tries[-1].split("-", 1)[1] in ("medium", "expert", "medium-expert") and tries[-1] not in portable:
            raise OtherDrawError(f"dataset {name!r}: made here with array hash 0123, ...: does not reproduce")
        made.append(tries[-1])

    monkeypatch.setattr(generate, "make_dataset", make)
    wanted = ["hopper-medium", "hopper-random", "hopper-expert", "ant-medium", "walker2d-medium-expert",
              "hopper-medium-replay", "ant-expert"]
    monkeypatch.setattr(pipeline, "queue_datasets", lambda path, native: wanted)
    monkeypatch.setattr(pipeline, "_not_made", lambda names: [n for n in names if n not in made])
    said = []
    monkeypatch.setattr(pipeline, "say", said.append)
    assert pipeline.data_for_queue(tmp_path / "q.txt") == "made"
    # the first native sampled one is tried and refused; the other two native ones are not tried
    assert tries == ["hopper-medium", "hopper-random", "ant-medium", "hopper-medium-replay", "ant-expert"]
    assert made == ["hopper-random", "ant-medium", "hopper-medium-replay", "ant-expert"]
    assert any(m.startswith("refused: dataset 'znsac-hopper-medium-v5'") for m in said)
    assert said[-1] == "the queue's datasets are made, but for those sampled in the native arithmetic"
    # a queue that makes data learns the same: it tries hopper-medium once, then makes walker2d-random
    q = tmp_path / "queue.txt"
    q.write_text("table1 hopper-medium td3_bc\ntable1 walker2d-random td3_bc\n")
    tries.clear()
    fresh = importlib.util.module_from_spec(SPEC)
    SPEC.loader.exec_module(fresh)  # another process: it has learnt nothing yet
    monkeypatch.setattr(fresh, "CLAIMS_DIR", tmp_path / "claims")
    monkeypatch.setattr(fresh, "say", said.append)
    monkeypatch.setattr(fresh, "mkl_intel_path", lambda cpuinfo=None, lib_dir=None: None)
    status = {"hopper-medium": False, "walker2d-random": False}
    calls, sleeps = fake_study(fresh, monkeypatch, status, {("table1", "hopper-medium"): 3,
                                                            ("table1", "walker2d-random"): 3})
    monkeypatch.setattr(fresh, "queue_datasets", lambda path, native: list(status))
    monkeypatch.setattr(fresh, "_not_made", lambda names: [n for n in names if not status[n]])
    monkeypatch.setattr(generate, "make_dataset", lambda name, progress: make(name, progress) or status.__setitem__(
        name.removeprefix("znsac-").removesuffix("-v5"), True))

    class Waited(Exception):
        pass

    def sleep(s):  # a wait would be for ever: no job here makes hopper-medium
        raise Waited

    monkeypatch.setattr(fresh.time, "sleep", sleep)
    fresh.queue(q, make_data=True)  # only hopper-medium is left, and no one makes it: the queue ends
    assert tries == ["hopper-medium", "walker2d-random"] and calls == [("table1", ("walker2d-random",))]
    assert said[-1] == ("queue done: the lines with runs left wait only for datasets this machine does not make "
                        "(hopper-medium; see the data chapter)")


def test_a_machine_that_refuses_a_random_dataset_makes_none_and_trains_on_none(pipeline, monkeypatch, tmp_path):
    from znsac import generate
    from znsac.errors import DataError, OtherDrawError

    tries = []

    def make(name, progress, _cache=None):
        tries.append(name)
        raise OtherDrawError(f"dataset {name!r}: made here with array hash 0123, ...: does not reproduce")

    monkeypatch.setattr(generate, "make_dataset", make)
    monkeypatch.setattr(pipeline, "queue_datasets", lambda path, native: ["hopper-random", "hopper-medium-replay"])
    monkeypatch.setattr(pipeline, "_not_made", lambda names: names)
    said = []
    monkeypatch.setattr(pipeline, "say", said.append)
    assert pipeline.data_for_queue(tmp_path / "q.txt") == "refused"
    assert tries == ["znsac-hopper-random-v5"] and said[-2] == "no dataset is made here"
    assert said[-1] == "data stopped: this machine does not reproduce the committed datasets"
    # the queue that would make the next dataset does not try it again, and ends: nothing is made here
    q = tmp_path / "queue.txt"
    q.write_text("table1 hopper-random td3_bc\n")
    calls, sleeps = fake_study(pipeline, monkeypatch, {"hopper-random": False}, {("table1", "hopper-random"): 3})
    monkeypatch.setattr(pipeline, "_not_made", lambda names: names)
    monkeypatch.setattr(pipeline.time, "time", lambda: 0.0)

    class Waited(Exception):
        pass

    def sleep(s):  # a wait would be for ever: no job here makes a dataset
        raise Waited

    monkeypatch.setattr(pipeline.time, "sleep", sleep)
    pipeline.queue(q, make_data=True)
    assert len(tries) == 1 and calls == []  # this process had learnt it: not tried again
    assert said[-1].startswith("queue done: the lines with runs left wait only for datasets this machine does not")
    # any other DataError (a missing behaviour file, say) is no verdict on the machine: it is raised
    monkeypatch.setattr(generate, "make_dataset", lambda name, progress, _cache=None: (_ for _ in ()).throw(
        DataError("behaviour policy missing: data/behaviour/hopper/medium.npz not found")))
    fresh = importlib.util.module_from_spec(SPEC)
    SPEC.loader.exec_module(fresh)
    monkeypatch.setattr(fresh, "CLAIMS_DIR", tmp_path / "claims")
    monkeypatch.setattr(fresh, "queue_datasets", lambda path, native: ["hopper-medium"])
    monkeypatch.setattr(fresh, "_not_made", lambda names: names)
    with pytest.raises(DataError, match="medium.npz not found"):
        fresh.data_for_queue(tmp_path / "q.txt")


def test_queue_data_first_makes_the_datasets_then_runs_the_queue_in_one_process(pipeline, monkeypatch, tmp_path):
    """The command line: ``queue --data-first [FILE]`` is the data job and then a queue, with one deadline."""
    steps = []
    status = ["made"]
    monkeypatch.setattr(pipeline, "data_for_queue", lambda path, until=None: steps.append(("data", path, until))
                        or status[0])
    monkeypatch.setattr(pipeline, "queue", lambda path, until=None, make_data=False: steps.append(
        ("queue", path, until, make_data)))
    monkeypatch.setenv("ZNSAC_UNTIL", "2026-12-18T13:30")
    q, until = tmp_path / "q.txt", sweep.parse_until("2026-12-18T13:30")
    pipeline.main(["queue", "--data-first", str(q)])
    assert steps == [("data", q, until), ("queue", q, until, True)]
    steps.clear()
    pipeline.main(["queue", str(q)])
    assert steps == [("queue", q, until, False)]
    steps.clear()
    pipeline.main(["queue", "--data-first"])
    assert [s[1] for s in steps] == [REPO / "study" / "queue.txt"] * 2
    steps.clear()
    status[0] = "refused"  # this machine refused a dataset: the queue makes none
    pipeline.main(["queue", "--data-first", str(q)])
    assert steps == [("data", q, until), ("queue", q, until, False)]
    with pytest.raises(SystemExit):
        pipeline.main(["queue", "a.txt", "b.txt"])


def test_a_line_that_keeps_runs_left_is_not_retried_and_the_queue_ends(pipeline, monkeypatch, tmp_path):
    q = tmp_path / "queue.txt"
    q.write_text("table1 hopper-medium td3_bc\nablation hopper-medium\n")
    made = {"hopper-medium": True}
    left = {("table1", "hopper-medium"): 3, ("ablation", "hopper-medium"): 2}
    calls, sleeps = fake_study(pipeline, monkeypatch, made, left,
                               train=lambda grid, d: 1 if grid == "table1" else 0)  # a run of table1 fails
    pipeline.queue(q)
    assert calls == [("table1", ("hopper-medium",)), ("ablation", ("hopper-medium",))] and sleeps == []


def test_a_line_the_code_cannot_read_is_skipped_with_its_reason_and_the_queue_goes_on(pipeline, monkeypatch,
                                                                                       tmp_path):
    q = tmp_path / "queue.txt"  # an algorithm not in the grid (a typo), then a runnable line
    q.write_text("ablation hopper-medium td3_bc,bcq\ntable1 hopper-medium td3_bc\n")
    made = {"hopper-medium": True}
    left = {("ablation", "hopper-medium"): 3, ("table1", "hopper-medium"): 3}
    calls, sleeps = fake_study(pipeline, monkeypatch, made, left)
    said = []
    monkeypatch.setattr(pipeline, "say", said.append)
    monkeypatch.setattr(pipeline, "_SKIPPED_LINES", set())
    pipeline.queue(q)
    assert calls == [("table1", ("hopper-medium",))] and sleeps == []
    skipped = [m for m in said if "skipped" in m]
    assert skipped == ["line 'ablation hopper-medium td3_bc,bcq' skipped: algos: bcq not in grid ablation "
                       "(td3_bc, sac_bc, znsac_bc)"]  # once, though the file is read after every sweep


def test_a_line_of_a_grid_the_code_does_not_know_is_left_out_and_said_once(pipeline, monkeypatch, tmp_path):
    q = tmp_path / "queue.txt"  # a queue file newer than the process reading it: a grid added since it started
    q.write_text("no_such_grid halfcheetah-expert\ntable1 hopper-medium td3_bc\n")
    said = []
    monkeypatch.setattr(pipeline, "say", said.append)
    monkeypatch.setattr(pipeline, "_SKIPPED_LINES", set())
    for _ in range(2):
        assert pipeline._read_queue(q) == [("table1", "hopper-medium", ["td3_bc"])]
    assert said == ["line 'no_such_grid halfcheetah-expert' skipped: grid 'no_such_grid' is unknown to the code this "
                    "queue runs (a queue file newer than the process: start the queue again to run it)"]


def test_the_file_is_read_again_after_every_sweep(pipeline, monkeypatch, tmp_path):
    q = tmp_path / "queue.txt"
    q.write_text("table1 hopper-medium td3_bc\n")
    made = {"hopper-medium": True, "hopper-random": True}
    left = {("table1", "hopper-medium"): 3, ("rho_sweep", "hopper-random"): 9}

    def train(grid, d):
        if grid == "table1":  # edited while the first sweep ran
            q.write_text("rho_sweep hopper-random\ntable1 hopper-medium td3_bc\n")
        return 0

    calls, _ = fake_study(pipeline, monkeypatch, made, left, train=train)
    pipeline.queue(q)
    assert calls == [("table1", ("hopper-medium",)), ("rho_sweep", ("hopper-random",))]


def test_with_a_deadline_every_sweep_gets_until_and_the_queue_stops_once_it_has_passed(pipeline, monkeypatch,
                                                                                       tmp_path):
    q = tmp_path / "queue.txt"
    q.write_text("table1 hopper-medium td3_bc\nablation hopper-medium\nrho_sweep hopper-medium\n")
    made = {"hopper-medium": True}
    left = {("table1", "hopper-medium"): 3, ("ablation", "hopper-medium"): 2, ("rho_sweep", "hopper-medium"): 9}
    clock = [1_000_000.0]
    untils = []

    def train(grid, d):  # each sweep takes an hour; the first one defers a run it had no time for
        clock[0] += 3600
        return 1 if grid == "table1" else 0

    calls, _ = fake_study(pipeline, monkeypatch, made, left, train=train)
    inner = pipeline.subprocess.call

    def call(cmd, **kw):
        untils.append(cmd[cmd.index("--until") + 1])
        return inner(cmd, **kw)

    monkeypatch.setattr(pipeline.subprocess, "call", call)
    monkeypatch.setattr(pipeline.time, "time", lambda: clock[0])
    pipeline.queue(q, until=clock[0] + 1.5 * 3600)
    # the table1 line (a run deferred) is not retried; the ablation line runs; then the deadline has passed
    assert calls == [("table1", ("hopper-medium",)), ("ablation", ("hopper-medium",))]
    from znsac.sweep import parse_until
    assert [parse_until(u) for u in untils] == [1_000_000.0 + 1.5 * 3600] * 2


def test_run_sh_status_gives_each_behaviour_runs_rate_and_time_left(tmp_path):
    import json
    import subprocess

    run = tmp_path / "behaviour" / "walker2d-s0"
    run.mkdir(parents=True)
    (run / "run.json").write_text(json.dumps({"env_steps": 100_000}))
    header = "env_step,updates,episodes,return_sampled,std_sampled,return_det,std_det,wall_s,snapshot\n"
    (run / "progress.csv").write_text(header + "10000,1,9,300.0,1.0,310.0,1.0,1000.0,s/a.npz\n"
                                      "20000,2,19,420.4,1.0,400.6,1.0,1100.0,s/b.npz\n")
    done = tmp_path / "behaviour" / "hopper-s0"  # finished: no rate, no time left
    done.mkdir()
    (done / "run.json").write_text(json.dumps({"env_steps": 20_000}))
    (done / "progress.csv").write_text(header + "20000,2,19,2000.0,1.0,2100.0,1.0,50.0,s/b.npz\n")
    out = subprocess.run(["bash", str(REPO / "study" / "run.sh"), "status"], capture_output=True, text=True,
                         env={"ZNSAC_RUNS": str(tmp_path), "PATH": "/usr/bin:/bin"}, check=True).stdout
    lines = out.splitlines()
    # 10,000 env steps in 100 s of training: 100 steps/s, 80,000 steps left = 800 s = 0.2 h
    assert "walker2d-s0: 20000 env steps, return sampled 420, deterministic 401, 100 env steps/s, 0.2 h to 100000" in lines
    assert "hopper-s0: 20000 env steps, return sampled 2000, deterministic 2100" in lines


def test_data_trains_only_tasks_without_committed_policies_and_unpacks_a_pack_first(pipeline, monkeypatch, tmp_path):
    from znsac import generate

    bdir = tmp_path / "behaviour"
    (bdir / "hopper").mkdir(parents=True)
    (bdir / "hopper" / generate.BEHAVIOUR_FILE).write_text("{}")  # hopper's policies are committed
    pack = tmp_path / "repo" / "data" / "runpacks" / "ant-s0"
    pack.mkdir(parents=True)
    (pack / generate.PACK_FILE).write_text("{}")  # ant was packed by an earlier session; walker2d was not
    calls = []
    monkeypatch.setattr(pipeline, "REPO", tmp_path / "repo")
    monkeypatch.setattr(pipeline, "RUNS", tmp_path / "runs")
    monkeypatch.setattr(generate, "DEFAULT_BEHAVIOUR_DIR", bdir)
    monkeypatch.setattr(generate, "unpack_run", lambda p, out: calls.append(("unpack", Path(p).name, Path(out).name)))
    monkeypatch.setattr(generate, "train_behaviour", lambda task, out, **kw: calls.append(("train", task)))
    monkeypatch.setattr(generate, "select_policies", lambda task, out, **kw: calls.append(("select", task)))
    monkeypatch.setattr(generate, "make_all", lambda tasks, kinds, **kw: calls.append(("make", tasks[0], tuple(kinds))))
    monkeypatch.setattr(pipeline, "_not_made", lambda names: names[:1])  # each task lacks its random dataset
    pipeline.data(["hopper", "ant", "walker2d"])
    assert calls == [("make", "hopper", ("random",)),
                     ("unpack", "ant-s0", "ant-s0"), ("train", "ant"), ("select", "ant"), ("make", "ant", ("random",)),
                     ("train", "walker2d"), ("select", "walker2d"), ("make", "walker2d", ("random",))]


def test_on_a_machine_that_re_makes_the_native_datasets_their_part_of_each_line_comes_first(pipeline, monkeypatch,
                                                                                             tmp_path):
    """Only such a machine trains on them (the AMD EPYCs of sessions 10-20 did not), any machine on the rest."""
    native = {"hopper-medium", "hopper-expert", "walker2d-medium-expert"}
    monkeypatch.setattr(generate, "sampled_natively",
                        lambda name, manifest=None: name.removeprefix("znsac-").removesuffix("-v5") in native)
    q = tmp_path / "queue.txt"
    q.write_text("table1 halfcheetah-medium td3_bc\ntable1 hopper-* td3_bc,sac_bc\n"
                 "rho_sweep hopper-medium,halfcheetah-medium-replay sac_bc\nablation walker2d-medium-expert td3_bc\n")
    as_written = [("table1", "halfcheetah-medium", ["td3_bc"]), ("table1", "hopper-*", ["td3_bc", "sac_bc"]),
                  ("rho_sweep", "hopper-medium,halfcheetah-medium-replay", ["sac_bc"]),
                  ("ablation", "walker2d-medium-expert", ["td3_bc"])]
    assert pipeline._read_queue(q) == as_written  # no record: this machine may not re-make them
    for dataset in ("znsac-hopper-random-v5", "znsac-halfcheetah-medium-v5"):  # re-made, but not native ones
        monkeypatch.setattr(generate, "reproduced_here", lambda manifest=None, d=dataset: [{"dataset": d}])
        assert pipeline._read_queue(q) == as_written
    monkeypatch.setattr(generate, "reproduced_here", lambda manifest=None: [{"dataset": "znsac-walker2d-medium-expert-v5"}])
    assert pipeline._read_queue(q) == [
        ("table1", "hopper-medium,hopper-expert", ["td3_bc", "sac_bc"]),  # in the grid's order
        ("rho_sweep", "hopper-medium", ["sac_bc"]),
        ("ablation", "walker2d-medium-expert", ["td3_bc"]),  # wholly native: moved, not repeated
        ("table1", "halfcheetah-medium", ["td3_bc"]), ("table1", "hopper-*", ["td3_bc", "sac_bc"]),
        ("rho_sweep", "hopper-medium,halfcheetah-medium-replay", ["sac_bc"])]


def test_the_committed_queue_names_only_real_grids_datasets_and_algorithms(pipeline):
    """A typo in study/queue.txt would only show when the queue reaches that line, hours in."""
    from znsac import sweep

    lines = pipeline._read_queue(REPO / "study" / "queue.txt")
    assert lines
    for grid, patterns, algos in lines:
        assert grid in sweep.GRIDS, grid
        g = sweep.GRIDS[grid]
        for p in patterns.split(","):
            assert any(pipeline.fnmatch.fnmatch(n, p) for n in g.datasets), (grid, p)
        assert set(algos) <= set(sweep.run_algos(g)), (grid, algos)


AMD = "vendor_id\t: AuthenticAMD\nmodel name\t: AMD EPYC\n"


@pytest.fixture
def real_mkl_intel_path(monkeypatch):
    """The pipeline module with its own ``mkl_intel_path`` (the ``pipeline`` fixture fakes it) and what it says."""
    mod = importlib.util.module_from_spec(SPEC)
    SPEC.loader.exec_module(mod)
    said = []
    monkeypatch.setattr(mod, "say", said.append)
    monkeypatch.delenv("ZNSAC_MKL_INTEL_PATH", raising=False)
    return mod, said


def test_mkl_intel_path_is_built_and_checked_only_on_an_amd_cpu(real_mkl_intel_path, monkeypatch, tmp_path):
    mod, said = real_mkl_intel_path
    assert mod.mkl_intel_path("vendor_id\t: GenuineIntel\n", lib_dir=tmp_path / "intel") is None
    monkeypatch.setenv("ZNSAC_MKL_INTEL_PATH", "0")
    assert mod.mkl_intel_path(AMD, lib_dir=tmp_path / "off") is None
    assert not (tmp_path / "intel").exists() and not (tmp_path / "off").exists() and said == []  # nothing built
    monkeypatch.delenv("ZNSAC_MKL_INTEL_PATH")
    if shutil.which("gcc") is None:
        pytest.skip("no gcc to build study/mkl_intel_cpu.c")
    lib = mod.mkl_intel_path(AMD, lib_dir=tmp_path / "amd")  # built, and MKL's products pass under it
    assert lib == str(tmp_path / "amd" / "mkl_intel_cpu.so") and Path(lib).is_file() and said == []
    assert sorted(p.name for p in (tmp_path / "amd").iterdir()) == ["mkl_intel_cpu.so"]  # no temporary left


def test_mkl_intel_path_that_cannot_be_built_or_fails_its_check_is_not_used(real_mkl_intel_path, monkeypatch,
                                                                           tmp_path):
    mod, said = real_mkl_intel_path

    def no_gcc(cmd, **kw):
        raise FileNotFoundError(2, "No such file or directory", cmd[0])

    monkeypatch.setattr(mod.subprocess, "run", no_gcc)
    assert mod.mkl_intel_path(AMD, lib_dir=tmp_path) is None
    assert len(said) == 1 and said[0].startswith("MKL keeps its code for non-Intel CPUs") and "gcc" in said[0]

    (tmp_path / "mkl_intel_cpu.so").write_bytes(b"")  # built already (newer than the source)
    monkeypatch.setattr(mod.subprocess, "run",
                        lambda cmd, **kw: mod.subprocess.CompletedProcess(cmd, 1, "", "AssertionError: MKL's bmm is off"))
    assert mod.mkl_intel_path(AMD, lib_dir=tmp_path) is None
    assert "failed the check (AssertionError: MKL's bmm is off)" in said[1]

    def too_slow(cmd, **kw):
        raise mod.subprocess.TimeoutExpired(cmd, kw["timeout"])

    monkeypatch.setattr(mod.subprocess, "run", too_slow)
    assert mod.mkl_intel_path(AMD, lib_dir=tmp_path) is None
    assert "failed the check" in said[2] and "timed out after 600 seconds" in said[2]


def test_the_queue_preloads_mkl_intel_path_into_its_sweeps(pipeline, monkeypatch, tmp_path):
    q = tmp_path / "queue.txt"
    q.write_text("table1 hopper-medium td3_bc\n")
    fake_study(pipeline, monkeypatch, {"hopper-medium": True}, {("table1", "hopper-medium"): 3})
    envs = []
    monkeypatch.setattr(pipeline.subprocess, "call", lambda cmd, **kw: envs.append(kw["env"]) or 0)
    monkeypatch.setattr(pipeline, "mkl_intel_path", lambda cpuinfo=None, lib_dir=None: "/lib/mkl_intel_cpu.so")
    monkeypatch.setenv("LD_PRELOAD", "/lib/other.so")
    pipeline.queue(q)
    assert envs[0]["LD_PRELOAD"] == "/lib/mkl_intel_cpu.so:/lib/other.so"  # the sweep's, with what was there
    monkeypatch.setattr(pipeline, "mkl_intel_path", lambda cpuinfo=None, lib_dir=None: None)
    monkeypatch.delenv("LD_PRELOAD")
    pipeline.queue(q)
    assert len(envs) == 2 and "LD_PRELOAD" not in envs[1]


def test_pipeline_preload_prints_the_ld_preload_a_sweep_gets_and_says_why_on_stderr(real_mkl_intel_path, monkeypatch,
                                                                                      capsys):
    """``study/run.sh sweep`` reads stdout as the sweep's LD_PRELOAD: only the value may be there."""
    mod, said = real_mkl_intel_path
    monkeypatch.setattr(mod, "say", lambda msg: print(msg))  # the real say prints to stdout
    monkeypatch.setattr(mod, "mkl_intel_path", lambda cpuinfo=None, lib_dir=None: "/lib/mkl_intel_cpu.so")
    monkeypatch.setenv("LD_PRELOAD", "/lib/other.so")
    mod.main(["preload"])
    out, err = capsys.readouterr()
    assert out == "/lib/mkl_intel_cpu.so:/lib/other.so\n"
    assert "the sweeps preload /lib/mkl_intel_cpu.so" in err
    monkeypatch.setattr(mod, "mkl_intel_path", lambda cpuinfo=None, lib_dir=None: None)
    monkeypatch.delenv("LD_PRELOAD")
    mod.main(["preload"])
    assert capsys.readouterr() == ("\n", "")  # no preload: an empty line, nothing said


def test_the_data_job_preloads_mkl_intel_path_only_on_an_amd_cpu_with_avx512(real_mkl_intel_path, monkeypatch):
    """Session 35's AMD EPYC (family 26, model 2) re-made the native walker2d-medium under the preload and refused
    it without; an EPYC without AVX-512 does not re-make them either way (session 14): its data job stays as it was."""
    mod, said = real_mkl_intel_path
    seen = []
    monkeypatch.setattr(mod, "mkl_intel_path", lambda cpuinfo=None, lib_dir=None: seen.append(cpuinfo) or "/lib/m.so")
    assert mod.data_preload(AMD + "flags\t: fpu avx2 avx512f avx512_bf16\n") == "/lib/m.so"
    assert mod.data_preload(AMD + "flags\t: fpu avx2\n") is None and len(seen) == 1
    # on an Intel CPU mkl_intel_path says None itself, whatever the flags
    monkeypatch.setattr(mod, "mkl_intel_path", lambda cpuinfo=None, lib_dir=None: None)
    assert mod.data_preload("vendor_id\t: GenuineIntel\nflags\t: avx512f\n") is None


def test_a_data_command_runs_again_under_the_data_preload_once_and_a_sweep_gets_it_once(pipeline, monkeypatch,
                                                                                        tmp_path):
    class Execd(Exception):
        pass

    execs, ran = [], []

    def execve(path, args, env):
        execs.append((path, args, env))
        raise Execd

    monkeypatch.setattr(pipeline.os, "execve", execve)
    monkeypatch.setattr(pipeline, "data_preload", lambda cpuinfo=None: "/lib/mkl_intel_cpu.so")
    monkeypatch.setattr(pipeline, "data_for_queue", lambda path, until=None: ran.append("data") or "made")
    monkeypatch.setattr(pipeline, "queue", lambda path, until=None, make_data=False: ran.append(("queue", make_data)))
    monkeypatch.delenv("ZNSAC_UNTIL", raising=False)
    monkeypatch.setenv("LD_PRELOAD", "/lib/other.so")
    with pytest.raises(Execd):
        pipeline.main(["queue", "--data-first"])
    (path, args, env), = execs
    assert args[1:] == [str(REPO / "study" / "pipeline.py"), "queue", "--data-first"] and path == args[0]
    assert env["LD_PRELOAD"] == "/lib/mkl_intel_cpu.so:/lib/other.so" and ran == []
    # the command run again has it: it runs, and its sweeps get the library once, not twice
    monkeypatch.setenv("LD_PRELOAD", env["LD_PRELOAD"])
    pipeline.main(["queue", "--data-first"])
    assert ran == ["data", ("queue", True)] and len(execs) == 1
    monkeypatch.setattr(pipeline, "mkl_intel_path", lambda cpuinfo=None, lib_dir=None: "/lib/mkl_intel_cpu.so")
    assert pipeline.sweep_env()["LD_PRELOAD"] == "/lib/mkl_intel_cpu.so:/lib/other.so"
    # a plain queue is run again too: its native lines go first only under the records made with the preload
    monkeypatch.delenv("LD_PRELOAD")
    with pytest.raises(Execd):
        pipeline.main(["queue"])
    assert execs[1][1][2:] == ["queue"] and execs[1][2]["LD_PRELOAD"] == "/lib/mkl_intel_cpu.so"
    # where there is no data preload, nothing is run again
    monkeypatch.setattr(pipeline, "data_preload", lambda cpuinfo=None: None)
    pipeline.main(["data", "--queue"])
    pipeline.main(["queue"])
    assert len(execs) == 2 and ran[2:] == ["data", ("queue", False)]


def test_supersede_moves_the_runs_on_arrays_the_manifest_no_longer_holds_and_nothing_else(pipeline, tmp_path):
    """The conversion of a dataset to another recipe: its old runs leave data/results, the others stay."""
    import json

    from znsac import book, results
    from znsac.config import Config
    from znsac.errors import ConfigError

    entry = generate.manifest_datasets(book.MANIFEST)["znsac-hopper-medium-v5"]
    study, old = tmp_path / "results", tmp_path / "superseded"

    def run(grid, seed, arrays):
        cfg = Config(algo="td3_bc", dataset="hopper-medium", seed=seed, steps=1000)
        d = study / grid / "reduced" / book.run_dir_name(cfg)
        d.mkdir(parents=True)
        meta = {"dataset": {"metadata": {"array_hash": arrays}}} if arrays else {}
        results.atomic_write_json(d / results.CONFIG_FILE, {"config": cfg.to_dict(), "meta": meta})
        results.atomic_write_json(d / results.DONE_FILE, {"status": "done", "steps": 1000})
        return d

    keep = [run("table1", 0, entry["array_hash"]), run("table1", 1, None)]  # the manifest's; unrecorded
    gone = run("ablation", 2, "f" * 64)
    assert pipeline.supersede(study, old) == [old / "ablation" / "reduced" / gone.name]
    assert all(d.is_dir() for d in keep) and not gone.exists()
    assert json.loads((old / "ablation" / "reduced" / gone.name / results.DONE_FILE).read_text())["steps"] == 1000
    assert pipeline.supersede(study, old) == []  # nothing left to move
    again = run("ablation", 2, "f" * 64)
    with pytest.raises(ConfigError, match=r"already exists; nothing was moved \(1 of 1 taken\)"):
        pipeline.supersede(study, old)
    assert again.is_dir()


def test_stage_adds_the_files_of_finished_runs_only(pipeline, tmp_path):
    """A session's closing commit: a finished run's record is staged whole; a run still training, its
    checkpoint and a committed run are not touched."""
    import subprocess

    from znsac import results

    repo = tmp_path / "repo"
    (repo / "results").mkdir(parents=True)
    git = lambda *a: subprocess.run(["git", *a], cwd=repo, capture_output=True, text=True, check=True).stdout
    git("init", "-q")
    (repo / ".gitignore").write_text("checkpoint.pt\n")

    def run(name, done):
        d = repo / "results" / "table1" / "reduced" / name
        d.mkdir(parents=True)
        results.atomic_write_json(d / results.CONFIG_FILE, {"config": {}})
        (d / "checkpoint.pt").write_bytes(b"x")
        if done:
            results.atomic_write_json(d / results.DONE_FILE, {"status": "done"})
        return d

    done, training = run("a__seed0", True), run("a__seed1", False)
    (repo / "results" / "table1" / "reduced" / "sweep.json").write_text('{"runs": {}}\n')  # the new grid's list
    (repo / "results" / "rho_sweep" / "reduced").mkdir(parents=True)
    (repo / "results" / "rho_sweep" / "reduced" / "sweep.json").write_text('{"runs": {}}\n')  # no run finished
    assert pipeline.stage_finished([repo / "results", repo / "absent"], repo) == [done]
    staged = git("diff", "--cached", "--name-only").split()
    assert staged == [f"results/table1/reduced/a__seed0/{f}" for f in (results.CONFIG_FILE, results.DONE_FILE)] \
        + ["results/table1/reduced/sweep.json"]
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "runs")
    assert pipeline.stage_finished([repo / "results"], repo) == []  # committed: nothing new
    assert git("status", "--short", "results").split() == ["??", "results/rho_sweep/", "??",
                                                            "results/table1/reduced/a__seed1/"]
    assert training.is_dir()
    (repo / "results" / "rate_probes.jsonl").write_text('{"core_s_per_step": 0.03}\n')  # a new CPU's probe
    assert pipeline.stage_finished([repo / "results"], repo) == []
    assert git("diff", "--cached", "--name-only").split() == ["results/rate_probes.jsonl"]
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "probe")
    results.atomic_write_json(training / results.DONE_FILE, {"status": "done"})  # the run a later sweep added
    (repo / "results" / "table1" / "reduced" / "sweep.json").write_text('{"runs": {"a__seed1": {}}}\n')
    (repo / "results" / "rho_sweep" / "reduced" / "sweep.json").write_text('{"runs": {"b": {}}}\n')
    assert pipeline.stage_finished([repo / "results"], repo) == [training]
    assert git("diff", "--cached", "--name-only").split() == \
        [f"results/table1/reduced/a__seed1/{f}" for f in (results.CONFIG_FILE, results.DONE_FILE)] \
        + ["results/table1/reduced/sweep.json"]  # the committed list, changed: staged with its new run


def test_convert_remakes_a_tasks_three_sampled_kinds_portable_at_once_then_supersedes(pipeline, monkeypatch, tmp_path):
    """One make_all for medium, expert and medium-expert (so medium-expert is the medium followed by the expert),
    then supersede; a task already portable, or an unknown one, is refused with nothing made."""
    import json

    from znsac.errors import ConfigError

    manifest = tmp_path / "manifest.json"
    entries = generate.manifest_datasets(generate.DEFAULT_MANIFEST)
    manifest.write_text(json.dumps({"datasets": entries}))
    monkeypatch.setattr(generate, "DEFAULT_MANIFEST", manifest)
    calls = []
    monkeypatch.setattr(generate, "make_all", lambda **kw: calls.append(("make_all", kw)) or {"made": [], "skipped": []})
    monkeypatch.setattr(pipeline, "supersede", lambda results_dir, to: calls.append(("supersede", results_dir, to)) or [])
    assert pipeline.convert("hopper", results_dir=tmp_path / "r", to=tmp_path / "s") == []
    assert calls == [("make_all", {"tasks": ["hopper"], "kinds": ["medium", "medium-expert", "expert"], "progress": False,
                                   "workers": 1, "arithmetic": "portable"}),
                     ("supersede", tmp_path / "r", tmp_path / "s")]
    calls.clear()
    with pytest.raises(ConfigError, match=r"convert halfcheetah: znsac-halfcheetah-medium-v5, .* are portable already"):
        pipeline.convert("halfcheetah")
    with pytest.raises(ConfigError, match="task: must be one of hopper, halfcheetah, walker2d, ant, got 'humanoid'"):
        pipeline.convert("humanoid")
    assert calls == []
