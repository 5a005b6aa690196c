"""A recipe planned into stage steps (``craft_cli.planning``): the corpus and bases, the
fine-tunes' runs and what each takes from its base, the evaluation points, one key for one
resolved setting."""

from __future__ import annotations

from types import SimpleNamespace

import pytest
from test_recipe import MINIMAL, error, parse

from stages.common.errors import BadInput


def test_pretrain_table_adds_a_base_per_policy_that_training_starts_from() -> None:
    from craft_cli.planning import plan_recipe
    from craft_cli.plans import load_stage

    text = """
[collect]
tasks = ["shaft_in_hole", "usb_insertion"]
[pretrain]
steps = 5
[train]
policies = ["flow", "act"]
steps = 3
"""
    plan = plan_recipe(parse(text), loader=load_stage, tasks=None)
    pretrains = [s for s in plan.steps if s.stage == "pretrain"]
    assert [s.id for s in pretrains] == ["pretrain flow", "pretrain act"]
    assert pretrains[0].inputs == {"datasets": ["convert shaft_in_hole", "convert usb_insertion"]}
    assert pretrains[1].config.policy == "act" and pretrains[1].config.steps == 5
    trains = [s for s in plan.steps if s.stage == "train"]
    assert {s.inputs["base"] for s in trains} == {"pretrain flow", "pretrain act"}
    assert all(s.inputs["base"] == f"pretrain {s.config.policy}" for s in trains)
    scratch = plan_recipe(parse(text.replace("steps = 3", "steps = 3\nfrom_scratch = true")),
                          loader=load_stage, tasks=None)
    assert all("base" not in s.inputs for s in scratch.steps if s.stage == "train")
    assert {s.stage for s in scratch.steps} >= {"pretrain"}
    plain = plan_recipe(parse(text.replace("[pretrain]\nsteps = 5\n", "")), loader=load_stage,
                        tasks=None)
    assert "pretrain" not in {s.stage for s in plain.steps}
    with pytest.raises(BadInput, match="from_scratch"):
        parse(MINIMAL + "[train]\nfrom_scratch = 1\n")


def test_eval_splits_add_rollouts_on_the_demonstrations_scenes() -> None:
    from craft_cli.planning import plan_recipe
    from craft_cli.plans import load_stage

    text = MINIMAL + ('[collect.options]\n[eval]\nsplits = ["eval", "train", "valid"]\n'
                      'trials = 3\nseed = 3000\n')
    plan = plan_recipe(parse(text.replace('task = "peg"', 'task = "shaft_in_hole"\nseed = 7')),
                       loader=load_stage, tasks=None)
    evals = [s for s in plan.steps if s.stage == "eval"]
    # train: the training demos' own seeds (the checkpoint knows them); valid: from 5000
    assert [(s.config.split, s.config.seed) for s in evals] == [
        ("eval", 3000), ("train", None), ("valid", 5000)]
    assert evals[1].id.endswith("(train scenes)") and evals[2].id.endswith("(valid scenes)")
    assert "'splits' in [eval] must hold only eval, valid, train, got ['test']" in error(
        MINIMAL + '[eval]\nsplits = ["test"]\n')


def test_the_default_rate_written_out_gives_the_same_keys() -> None:
    """`rate = 20` (the default) sets the demos' command rate; convert takes theirs."""
    from craft_cli.planning import plan_recipe
    from craft_cli.plans import load_stage

    plain = MINIMAL.replace('task = "peg"', 'task = "shaft_in_hole"')
    keys = [[(s.id, s.key) for s in plan_recipe(parse(text), loader=load_stage, tasks=None).steps
             if s.stage in ("collect", "convert")]
            for text in (plain, plain + "[convert]\nrate = 20\n", plain + "[convert]\nrate = 20.0\n")]
    assert keys[0] == keys[1] == keys[2]
    other = plan_recipe(parse(plain + "[convert]\nrate = 25\n"), loader=load_stage, tasks=None)
    assert other.steps[0].config.rate_hz == 25.0 and other.steps[0].key != keys[0][0][1]


def test_a_fine_tune_takes_its_base_s_shapes_and_a_run_may_pretrain_its_own() -> None:
    from craft_cli.planning import plan_recipe
    from craft_cli.plans import load_stage

    text = MINIMAL.replace('task = "peg"', 'task = "shaft_in_hole"') + """
[pretrain]
steps = 40
[pretrain.options]
keypoint_stride = 16
[train]
variants = ["base"]
steps = 30
runs = { shared = {}, fine = { pretrain = { keypoint_stride = 8, steps = 50 } } }
[train.options]
encoder = "frozen"
"""
    plan = plan_recipe(parse(text), loader=load_stage, tasks=None)
    by_stage = {stage: [s for s in plan.steps if s.stage == stage]
                for stage in ("pretrain", "features", "train")}
    shared, fine = by_stage["pretrain"]
    assert (shared.id, fine.id) == ("pretrain flow", "pretrain flow run fine")
    assert (shared.config.keypoint_stride, shared.config.steps) == (16, 40)
    assert (fine.config.keypoint_stride, fine.config.steps) == (8, 50)
    assert shared.key != fine.key
    trains = {s.id.rsplit(" run ", 1)[1]: s for s in by_stage["train"]}
    # each fine-tune takes its own base's encoder, which [train.options] does not repeat
    assert trains["shared"].inputs["base"] == shared.id
    assert trains["fine"].inputs["base"] == fine.id
    assert (trains["shared"].config.keypoint_stride, trains["fine"].config.keypoint_stride) == (
        16, 8)
    # one feature cache per base
    assert [f.inputs["base"] for f in by_stage["features"]] == [shared.id, fine.id]
    assert trains["fine"].inputs["features"] == by_stage["features"][1].id
    # runs whose every one has a base of its own: no shared base; bases alike are one
    only = plan_recipe(parse(text.replace(
        "shared = {}, ", "again = { pretrain = { steps = 50, keypoint_stride = 8 } }, ")),
        loader=load_stage, tasks=None)
    assert [s.id for s in only.steps if s.stage == "pretrain"] == ["pretrain flow run again"]
    assert len({s.inputs["base"] for s in only.steps if s.stage == "train"}) == 1
    # the recipe setting a shape its base does not have: refused at planning, both named
    with pytest.raises(BadInput, match=r"\[train\] runs.shared: keypoint_stride = 8, but its "
                       r"base \(pretrain flow\) is trained with 16"):
        plan_recipe(parse(text.replace('encoder = "frozen"', 'encoder = "frozen"\n'
                                       'keypoint_stride = 8')), loader=load_stage, tasks=None)
    assert "runs.fine.pretrain must be a table of pretraining settings" in error(
        MINIMAL + "[pretrain]\n[train]\nruns = { fine = { pretrain = 8 } }\n")
    assert "runs.fine.pretrain: a base of its own needs a [pretrain] table" in error(
        MINIMAL + "[train]\nruns = { fine = { pretrain = { steps = 3 } } }\n")


def test_runs_train_each_setting_and_snapshots_add_the_learning_curve() -> None:
    from craft_cli.planning import plan_recipe
    from craft_cli.plans import load_stage

    text = MINIMAL.replace('task = "peg"', 'task = "shaft_in_hole"') + """
[train]
variants = ["base"]
steps = 30
runs = { ee = {}, joint = { action_mode = "relative", steps = 60 } }
[train.options]
snapshots = true
checkpoints = 3
[eval]
snapshots = true
trials = 2
"""
    plan = plan_recipe(parse(text), loader=load_stage, tasks=None)
    trains = [s for s in plan.steps if s.stage == "train"]
    assert [(s.config.action_mode, s.config.steps) for s in trains] == [("ee", 30),
                                                                          ("relative", 60)]
    assert trains[1].id.endswith(" run joint") and trains[0].key != trains[1].key
    evals = [(s.inputs["checkpoint"], s.config.split, s.config.snapshot)
             for s in plan.steps if s.stage == "eval"]
    ee, joint = (t.id for t in trains)
    assert evals == [(ee, "eval", 0), (ee, "valid", 0), (ee, "valid", 10),
                     (ee, "valid", 20), (joint, "eval", 0), (joint, "valid", 0),
                     (joint, "valid", 20), (joint, "valid", 40)]
    # the curve's points are not filmed; the held-out trials are, unless the recipe says
    videos = {(s.config.split, s.config.videos) for s in plan.steps if s.stage == "eval"}
    assert videos == {("eval", 2), ("valid", 0)}
    filmed = plan_recipe(parse(text + "[eval.options]\nvideos = 1\n"), loader=load_stage,
                         tasks=None)
    assert {s.config.videos for s in filmed.steps if s.stage == "eval"} == {1}
    assert "'ee' must be a table of training settings, got integer" in error(
        MINIMAL + "[train]\nruns = { ee = 3 }\n")
    with pytest.raises(BadInput, match=r"\[train\] runs.ee: TrainConfig has no field 'action_moda'"):
        plan_recipe(parse(MINIMAL.replace("peg", "shaft_in_hole")
                          + '[train]\nruns = { ee = { action_moda = "ee" } }\n'),
                    loader=load_stage, tasks=None)


def test_a_pretraining_corpus_is_collected_apart_over_every_variant() -> None:
    from craft_cli.planning import plan_recipe
    from craft_cli.plans import load_stage

    registry = {"usb_insertion": SimpleNamespace(variants=("nominal", "ood-task")),
                "shaft_in_hole": SimpleNamespace(variants=("nominal",))}
    text = """
[collect]
tasks = ["shaft_in_hole", "usb_insertion"]
episodes = 10
[pretrain]
episodes = 30
corpus_seed = 5000
steps = 5
"""
    plan = plan_recipe(parse(text), loader=load_stage, tasks=registry)
    corpus = [s for s in plan.steps if s.stage == "collect" and "corpus" in s.id]
    assert [(s.config.task, s.config.variant) for s in corpus] == [
        ("shaft_in_hole", "nominal"), ("usb_insertion", "nominal"), ("usb_insertion", "ood-task")]
    assert all(s.config.episodes == 30 and s.config.seed == 5000 for s in corpus)
    pretrain = next(s for s in plan.steps if s.stage == "pretrain")
    assert pretrain.inputs["datasets"] == [f"convert {s.id[len('collect '):]}" for s in corpus]
    fine = [s for s in plan.steps if s.stage == "collect" and "corpus" not in s.id]
    assert all(s.config.seed == 0 and s.config.episodes == 10 for s in fine)
    assert "overlap" in error(text.replace("corpus_seed = 5000", "corpus_seed = 5"))


def test_a_frozen_encoder_plans_one_feature_cache_per_task_and_backbone() -> None:
    from craft_cli.planning import plan_recipe
    from craft_cli.plans import load_stage

    text = """
[collect]
tasks = ["shaft_in_hole", "usb_insertion"]
[pretrain]
steps = 5
[train]
variants = ["base", "craft"]
seeds = [0, 1]
steps = 3
[train.options]
encoder = "frozen"
"""
    plan = plan_recipe(parse(text), loader=load_stage, tasks=None)
    features = [s for s in plan.steps if s.stage == "features"]
    assert [s.id for s in features] == ["features shaft_in_hole flow", "features usb_insertion flow"]
    assert features[0].inputs == {"dataset": "convert shaft_in_hole", "base": "pretrain flow"}
    trains = [s for s in plan.steps if s.stage == "train"]
    assert len(trains) == 8 and all(s.config.encoder == "frozen" for s in trains)
    assert {s.inputs["features"] for s in trains} == {f.id for f in features}
    with pytest.raises(BadInput, match=r"encoder = 'frozen'.*\[pretrain\] table"):
        plan_recipe(parse(text.replace("[pretrain]\nsteps = 5\n", "")), loader=load_stage,
                    tasks=None)


def test_workers_given_to_a_run_change_its_runtime_and_no_key() -> None:
    from craft_cli.commands.run import parse_workers
    from craft_cli.planning import plan_recipe
    from craft_cli.plans import load_stage, with_workers

    text = """
[collect]
task = "shaft_in_hole"
workers = 2
[train]
variants = ["base", "craft"]
steps = 3
workers = 2
[eval]
workers = 2
"""
    plan = plan_recipe(parse(text), loader=load_stage, tasks=None)
    runtime = {s.stage: s.runtime for s in plan.steps}
    assert runtime["eval"]["workers"] == 2 and runtime["train"] == {"threads": 1}
    serial = with_workers(plan, parse_workers(["eval=1"]))
    assert [(s.id, s.key) for s in serial.steps] == [(s.id, s.key) for s in plan.steps]
    by_stage = {s.stage: s for s in serial.steps}
    assert by_stage["eval"].runtime["workers"] == 1
    assert by_stage["collect"].runtime == runtime["collect"]
    assert by_stage["train"].runtime == {"threads": 1}  # a training's threads stay the recipe's
    every = with_workers(plan, parse_workers(["4", "eval=1"]))  # a stage's own count wins
    counts = {s.stage: s.runtime.get("workers") for s in every.steps}
    assert counts["collect"] == 4 and counts["eval"] == 1 and counts["train"] is None
    with pytest.raises(BadInput, match="'train' takes no worker count here: a training's "
                                       "thread count changes its rounding"):
        with_workers(plan, parse_workers(["train=1"]))
    with pytest.raises(BadInput, match="'report' takes no worker count here; the stages that "
                                       "do: collect, eval"):
        with_workers(plan, parse_workers(["report=2"]))
    with pytest.raises(BadInput, match="a worker count is 1 to 256"):
        with_workers(plan, {"eval": 0})
    with pytest.raises(BadInput, match="give N or STAGE=N"):
        parse_workers(["eval=two"])
