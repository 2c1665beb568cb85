"""Population SB-RPG (torch_lq.trainers.population): the same algorithm as the single-learner trainer,
learners independent bit for bit, per-learner budgets, refusals, CUDA."""
import statistics

import pytest
import torch

from torch_lq.trainers.population import PopulationSBRPGTrainer, train_population
from torch_lq.trainers.sbrpg import SBRPGTrainer, train_sbrpg


def test_learners_behave_like_the_single_learner_trainer(paper_system):
    """Over 8 seeds at 2e5 steps, the median final error of the population's learners is within a factor
    of 2 of the single-learner trainer's with the same estimator (noise control variates: the population
    does not implement the pathwise ones)."""
    seeds = list(range(8))
    population = train_population(paper_system, budget=200_000, seeds=seeds)
    single = [train_sbrpg(paper_system, budget=200_000, seed=seed, control_variates="noise") for seed in seeds]
    med_pop = statistics.median(r.relative_error for r in population)
    med_single = statistics.median(r.relative_error for r in single)
    assert 0.5 < med_pop / med_single < 2, (med_pop, med_single)
    assert all(r.admissible and r.stopped is None for r in population)


@pytest.mark.parametrize("which", ["paper", "random"])
@pytest.mark.parametrize("control_variates", ["noise", "none"])
def test_estimates_equal_sbrpg_loss_on_the_same_batch(which, control_variates, paper_system, random_system):
    """The population's estimator on a batch of PerturbedRolloutCollector equals SBRPGLoss's on it."""
    system = paper_system if which == "paper" else random_system
    M = 100
    single = SBRPGTrainer(system, budget=10 ** 7, seed=0, rollouts=M, control_variates=control_variates)
    batch = single._next_batch()
    want = single.loss(batch)
    population = PopulationSBRPGTrainer(system, seeds=[0], budget=10 ** 7, rollouts=M,
                                        control_variates=control_variates)
    blocks = lambda v: v.reshape(4, M, *v.shape[1:])[None]                   # noqa: E731
    sums = [blocks(batch[key].sum(dim)) for key, dim in (("discounted_cost", -1), ("discounted_state_moment", -3),
                                                         ("discounted_noise_state", -3),
                                                         ("discounted_noise_moment", -3))]
    U, V = batch["perturbation", "K"][:M, 0][None], batch["perturbation", "L"][2 * M:3 * M, 0][None]
    got = population.estimate(*sums, U, V)
    direction = torch.linalg.solve(want["state_covariance"], want["grad_K"].mT).mT
    tol = dict(rtol=1e-9, atol=1e-12)
    torch.testing.assert_close(got.grad_Sigma[0], want["grad_Sigma"], **tol)
    torch.testing.assert_close(got.curvature[0], want["control_curvature"], **tol)
    torch.testing.assert_close(got.direction_K[0], direction, **tol)
    torch.testing.assert_close(got.cost[0], want["cost_estimate"], **tol)
    assert bool(got.finite[0])


def test_a_diverging_learner_does_not_affect_the_others(paper_system):
    """Learner 1 takes enormous fixed steps with no cost test and diverges; learners 0 and 2 end exactly
    as in the population without it (K, Σ, env steps, history, bit for bit)."""
    common = dict(budget=60_000, rollouts=20, step_rule="fixed", probe_rollouts=0, lr_Sigma=0.05)
    with_it = train_population(paper_system, seeds=[0, 7, 2], lr_K=[0.05, 500.0, 0.05], **common)
    without = train_population(paper_system, seeds=[0, 2], lr_K=0.05, **common)
    assert with_it[1].stopped is not None or not with_it[1].admissible
    assert with_it[1].env_steps < with_it[0].env_steps
    for a, b in zip((with_it[0], with_it[2]), without):
        assert torch.equal(a.K, b.K) and torch.equal(a.Sigma, b.Sigma)
        assert a.env_steps == b.env_steps and a.history == b.history and a.stopped is None


def test_rejections_of_one_learner_do_not_hold_back_the_others(paper_system):
    """With the cost test on, learners reject different numbers of steps; each still equals its solo run."""
    kwargs = dict(budget=40_000, rollouts=20, lr_K=[2.0, 0.5], lr_Sigma=[2.0, 0.5])
    trainer = PopulationSBRPGTrainer(paper_system, seeds=[3, 4], **kwargs)
    while trainer.step():
        pass
    solo = PopulationSBRPGTrainer(paper_system, seeds=[4], budget=40_000, rollouts=20, lr_K=0.5, lr_Sigma=0.5)
    while solo.step():
        pass
    assert int(trainer.rejected[0]) > int(trainer.rejected[1])
    assert torch.equal(trainer.K[1], solo.K[0]) and int(trainer.env_steps[1]) == int(solo.env_steps[0])


def test_budget_is_per_learner_and_never_exceeded(paper_system):
    budget = 50_000
    trainer = PopulationSBRPGTrainer(paper_system, seeds=[0, 1, 2, 3], budget=budget, rollouts=25, lr_K=[0.5, 0.5, 3.0, 3.0])
    batches = torch.zeros(4, dtype=torch.int64)
    while True:
        before, active = trainer.env_steps.clone(), trainer.active()
        if not trainer.step():
            break
        batches += active
        extra = trainer.env_steps - before - active * trainer.frames_per_batch     # this iteration's cost tests
        assert (extra >= 0).all() and (extra % trainer.probe_frames == 0).all() and (extra[~active] == 0).all()
        assert (trainer.env_steps <= budget).all()
    steps = trainer.env_steps
    assert (steps + trainer.frames_per_batch > budget).all()          # each ran until its own budget was spent
    assert len(set(steps.tolist())) > 1 and len(set(batches.tolist())) > 1    # and they spent it differently
    results = train_population(paper_system, seeds=[0, 1], budget=budget, rollouts=25)
    assert [r.env_steps for r in results] == [r.history[-1]["env_steps"] for r in results]
    assert all(r.env_steps <= budget for r in results)


def test_history_rows_and_result_fields(paper_system):
    results = train_population(paper_system, seeds=[5], budget=30_000, rollouts=20, history_every=2)
    history = results[0].history
    assert history[0]["iteration"] == 0 and history[0]["env_steps"] == 0
    assert [row["iteration"] for row in history[1:-1]] == list(range(2, history[-1]["iteration"], 2))
    assert results[0].relative_error < history[0]["rel_error"]


def test_one_point_paper_settings_and_float32_run(paper_system):
    from torch_lq.trainers.sbrpg import PAPER_SETTINGS
    paper = train_population(paper_system, seeds=[0, 1, 2, 3], budget=100_000, **PAPER_SETTINGS)
    solo = [train_sbrpg(paper_system, seed=seed, budget=100_000, **PAPER_SETTINGS) for seed in range(4)]
    ratio = statistics.median(r.relative_error for r in paper) / statistics.median(r.relative_error for r in solo)
    assert 1 / 1.5 < ratio < 1.5 and [r.env_steps for r in paper] == [r.env_steps for r in solo]
    f32 = train_population(paper_system, seeds=[0, 1, 2, 3], budget=200_000, dtype=torch.float32)
    f64 = train_population(paper_system, seeds=[0, 1, 2, 3], budget=200_000)
    ratio = statistics.median(r.relative_error for r in f32) / statistics.median(r.relative_error for r in f64)
    assert f32[0].K.dtype == torch.float64 and 0.5 < ratio < 2


def test_refusals(paper_system):
    with pytest.raises(ValueError, match="seeds"):
        PopulationSBRPGTrainer(paper_system, seeds=[], budget=100_000)
    with pytest.raises(TypeError, match="seeds\\[1\\]"):
        PopulationSBRPGTrainer(paper_system, seeds=[0, 1.5], budget=100_000)
    with pytest.raises(ValueError, match="lr_K must be one value or one per learner \\(2\\)"):
        PopulationSBRPGTrainer(paper_system, seeds=[0, 1], lr_K=[0.5], budget=100_000)
    with pytest.raises(ValueError, match="lr_Sigma"):
        PopulationSBRPGTrainer(paper_system, seeds=[0, 1], lr_Sigma=[0.5, -1.0], budget=100_000)
    with pytest.raises(ValueError, match="pathwise"):
        PopulationSBRPGTrainer(paper_system, seeds=[0], control_variates="pathwise", budget=100_000)
    with pytest.raises(TypeError, match="bogus"):
        PopulationSBRPGTrainer(paper_system, seeds=[0], bogus=1, budget=100_000)
    with pytest.raises(ValueError, match="below one batch"):
        PopulationSBRPGTrainer(paper_system, seeds=[0], budget=100)


@pytest.mark.gpu
def test_population_on_cuda_matches_cpu_statistically(paper_system):
    seeds = list(range(8))
    cuda = train_population(paper_system, budget=200_000, seeds=seeds, device="cuda")
    cpu = train_population(paper_system, budget=200_000, seeds=seeds)
    ratio = statistics.median(r.relative_error for r in cuda) / statistics.median(r.relative_error for r in cpu)
    assert 0.5 < ratio < 2 and all(r.admissible for r in cuda)
    assert all(r.K.device.type == "cpu" for r in cuda)


def test_cli_seeds_json_and_refusals(capsys):
    import json

    from torch_lq.cli import main
    assert main(["train", "paper", "--algo", "sbrpg", "--seeds", "2", "--seed", "5", "--budget", "30000",
                 "--rollouts", "20", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert [run["seed"] for run in out["runs"]] == [5, 6] and out["wall_s"] > 0
    assert all(set(run) == {"seed", "K", "Sigma", "cost", "relative_error", "env_steps", "admissible"}
               and run["env_steps"] <= 30000 and run["admissible"] for run in out["runs"])
    assert main(["train", "paper", "--algo", "rpg", "--seeds", "2"]) == 2
    assert "--seeds does not apply to --algo rpg" in capsys.readouterr().err
    assert main(["train", "paper", "--algo", "sbrpg", "--seeds", "2", "--budget", "100"]) == 2
    assert "below one batch" in capsys.readouterr().err
    if not torch.cuda.is_available():
        assert main(["train", "paper", "--algo", "sbrpg", "--seeds", "2", "--device", "cuda"]) == 2
        assert "CUDA is not available" in capsys.readouterr().err
