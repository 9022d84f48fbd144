"""GPL-Q (trainer/gpl/): the coordination graph's arithmetic, open teams, learning, storage."""

from __future__ import annotations

import itertools
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from policy_store.artifacts import encode_safetensors
from policy_store.errors import InvalidInputError
from policy_store.networks import build_module, expected_tensors, init_tensors, parse_spec
from policy_store.networks.numpy_forward import FastNetwork
from policy_store.store import PolicyStore
from trainer.architecture import paper_spec
from trainer.evaluate import Scenario, evaluate
from trainer.executors import InlineExecutor
from trainer.gpl import (
    GPLActor,
    GPLConfig,
    GPLNetwork,
    OpenForaging,
    gpl_spec,
    joint_q,
    load_network,
    marginal_q,
    open_episodes,
    open_returns,
    teammate_actions,
    train_gpl,
)
from trainer.plan import parse_plan
from trainer.runner import run_plan

TINY = {"field_size": 5, "food_count": 1, "max_steps": 25, "max_food_level": 1, "max_player_level": 1}
SMALL_NET = {"encoder_hidden": (64,), "type_dim": 32, "utility_hidden": (32,), "model_hidden": (32,),
             "message_dim": 16, "pair_rank": 4}
LEARNING = GPLConfig(**SMALL_NET, learning_rate=1e-3, gamma=0.9, parallel_envs=8, update_every=1,
                     epsilon_fraction=0.6, max_agents=2, leave_probability=0.02, enter_probability=0.05)


def _teammate(shape: tuple[int, ...] = (4, 5, 5), seed: int = 0) -> FastNetwork:
    """A random-weight task policy for the teammates (what they do only has to be fixed)."""
    spec = parse_spec(paper_spec("task", list(shape), action_count=6))
    return FastNetwork(spec, init_tensors(spec, seed))


def _network(input_shape: tuple[int, ...] = (4, 5, 5), seed: int = 0) -> GPLNetwork:
    torch.manual_seed(seed)
    return GPLNetwork(parse_spec(gpl_spec(input_shape, 6, GPLConfig(**SMALL_NET))))


# -- the coordination graph, worked by hand ------------------------------------------------------


def _hand_example() -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Learner 0 and teammates 1, 2 (slot 3 absent, filled with junk); 2 actions, rank 1.

    Q_0 = [1, 0], Q_1 = [0, 2], Q_2 = [1, 1];
    Q_01(a0, a1) = C01[a0]·C10[a1] = [[0, 1], [0, 0]]; Q_02 = [[0, 0], [2, 2]]; Q_12 = [[0, 3], [0, 3]].
    """
    individual = torch.tensor([[[1.0, 0.0], [0.0, 2.0], [1.0, 1.0], [50.0, -50.0]]])
    factors = torch.full((1, 4, 4, 2, 1), 9.0)  # junk everywhere the graph has no edge
    c = factors[0, :, :, :, 0]
    c[0, 1], c[1, 0] = torch.tensor([1.0, 0.0]), torch.tensor([0.0, 1.0])
    c[0, 2], c[2, 0] = torch.tensor([0.0, 2.0]), torch.tensor([1.0, 1.0])
    c[1, 2], c[2, 1] = torch.tensor([1.0, 1.0]), torch.tensor([0.0, 3.0])
    probs = torch.tensor([[[0.3, 0.7], [0.5, 0.5], [0.25, 0.75], [0.9, 0.1]]])
    mask = torch.tensor([[True, True, True, False]])
    return individual, factors, probs, mask


def test_marginal_q_matches_the_hand_computed_example() -> None:
    individual, factors, probs, mask = _hand_example()
    # a0 = 0: Q_0 1 + E[Q_1] 1 + E[Q_2] 1 + E[Q_01(0, ·)] 0.5 + E[Q_02(0, ·)] 0 + E[Q_12] 0.75·3 = 5.75
    # a0 = 1: Q_0 0 + 1 + 1 + E[Q_01(1, ·)] 0 + E[Q_02(1, ·)] 2 + 2.25 = 6.25
    q = marginal_q(individual, factors, probs, mask)
    assert q.tolist() == [[5.75, 6.25]]


def test_joint_q_and_the_marginal_agree_with_enumerating_the_joint_actions() -> None:
    individual, factors, probs, mask = _hand_example()
    # One joint action by hand: a = (1, 0, 1): Q_0(1) 0 + Q_1(0) 0 + Q_2(1) 1 + Q_01(1,0) 0 + Q_02(1,1) 2
    # + Q_12(0,1) 3 = 6.
    assert joint_q(individual, factors, torch.tensor([[1, 0, 1, 0]]), mask).item() == pytest.approx(6.0)
    expected = torch.zeros(2)
    for a0, a1, a2 in itertools.product(range(2), repeat=3):
        value = joint_q(individual, factors, torch.tensor([[a0, a1, a2, 1]]), mask)[0]
        expected[a0] += probs[0, 1, a1] * probs[0, 2, a2] * value
    assert torch.allclose(marginal_q(individual, factors, probs, mask)[0], expected)


def test_alone_the_learner_values_are_its_individual_utilities() -> None:
    individual, factors, probs, _ = _hand_example()
    alone = torch.tensor([[True, False, False, False]])
    assert marginal_q(individual, factors, probs, alone).tolist() == [[1.0, 0.0]]


# -- any team size -------------------------------------------------------------------------------


@pytest.mark.parametrize("agents", [1, 2, 3, 4, 5])
def test_one_network_acts_for_any_number_of_agents(agents: int) -> None:
    net = _network()
    batch = 3
    obs = torch.rand(batch, agents, 4, 5, 5)
    mask = torch.ones(batch, agents, dtype=torch.bool)
    if agents > 2:
        mask[1, 1] = False  # someone absent in the middle of a row
    out, state = net(obs, mask, net.initial_state(batch, agents))
    assert out.q.shape == (batch, 6)
    assert out.individual.shape == (batch, agents, 6)
    assert out.factors.shape == (batch, agents, agents, 6, 4)
    assert out.model_logits.shape == (batch, agents, 6)
    assert all(s.shape == (batch, agents, 32) for s in state)
    assert torch.isfinite(out.q).all()
    if agents > 2:
        assert all(float(s[1, 1].detach().abs().sum()) == 0.0 for s in state)  # absent: no history kept
    # An absent agent's view does not matter.
    if agents > 2:
        obs2 = obs.clone()
        obs2[1, 1] = 7.0
        out2, _ = net(obs2, mask, net.initial_state(batch, agents))
        assert torch.allclose(out.q, out2.q)


def test_open_foraging_teammates_enter_and_leave() -> None:
    world = OpenForaging(4, TINY | {"field_size": 6, "max_steps": 200}, np.random.default_rng(3),
                         min_agents=1, leave_probability=0.2, enter_probability=0.3)
    views, mask = world.reset(0)
    sizes = {int(mask.sum())}
    for _ in range(60):
        _, _, terminated, truncated = world.step(np.zeros(4, dtype=np.int64))
        if terminated or truncated:
            break
        world.change_team()
        views, mask = world.observe(), world.present.copy()
        assert mask[0]
        assert len(world.env.lbf.players) == int(mask.sum())
        assert not views[~mask].any()  # absent slots see nothing
        assert all(views[s, 0].sum() > 0 for s in np.flatnonzero(mask))  # own level layer set
        sizes.add(int(mask.sum()))
    assert len(sizes) >= 3


def test_timers_turn_the_team_over_as_gpls_open_lbf_does() -> None:
    """Stays of 10-19 steps, absences of 15-24, never fewer than two agents once two are present."""
    world = OpenForaging(5, {"max_steps": 400}, np.random.default_rng(1), min_agents=2,
                         turnover="timers")
    _, mask = world.reset(0)
    history = [mask.copy()]
    for _ in range(300):
        _, _, terminated, truncated = world.step(np.zeros(5, dtype=np.int64))
        if terminated or truncated:
            break
        world.change_team()
        mask = world.present.copy()
        assert mask[0] and mask.sum() >= 2
        assert len(world.env.lbf.players) == int(mask.sum())
        history.append(mask)
    runs = {True: [], False: []}  # lengths of each teammate's completed stays and absences
    h = np.array(history)
    for slot in range(1, 5):
        values, start = h[:, slot], 0
        for t in range(1, len(values)):
            if values[t] != values[t - 1]:
                if start > 0:  # the first run may have started before the episode
                    runs[bool(values[t - 1])].append(t - start)
                start = t
    assert len(runs[True]) >= 10 and len(runs[False]) >= 10
    # A stay ends when due unless only two are left (then later); an absence ends when due.
    assert min(runs[True]) >= 10 and np.median(runs[True]) <= 19
    assert min(runs[False]) >= 15 and max(runs[False]) <= 24
    with pytest.raises(ValueError, match="turnover"):
        OpenForaging(3, {}, np.random.default_rng(0), turnover="sometimes")
    with pytest.raises(ValueError, match="stay_steps"):
        GPLConfig(stay_steps=(5, 2))


def test_coordinates_are_each_agents_cell_and_level_then_the_food_left() -> None:
    from trainer import envs

    env = envs.make("foraging", n_agents=3, food_count=4)
    env.reset(seed=5)
    lbf = env.lbf
    foods = [(r, c, lbf.field[r, c]) for r in range(8) for c in range(8) if lbf.field[r, c]]
    for i, agent in enumerate(env.possible_agents):
        x = env.coordinate_observation(agent)
        player = lbf.players[i]
        assert x.shape == (15,) and tuple(x[:3]) == (*player.position, player.level)
        assert [tuple(f) for f in x[3:].reshape(4, 3)][:len(foods)] == foods  # row-major
    r, c, _ = foods[0]
    lbf.field[r, c] = 0  # eaten: the rest move up a slot, the last is padded
    x = env.coordinate_observation("agent_0").reshape(-1, 3)
    assert [tuple(f) for f in x[1:len(foods)]] == foods[1:] and tuple(x[len(foods)]) == (-1, -1, 0)
    world = OpenForaging(4, TINY, np.random.default_rng(0), observation="coordinates")
    views, mask = world.reset(0)
    inputs = world.inputs(views)
    assert world.input_shape == (6,) and inputs.shape == (4, 6)
    assert not inputs[~mask].any() and (inputs[mask, 2] >= 1).all()  # levels of those present
    result = train_gpl(_teammate(), GPLConfig(**SMALL_NET, parallel_envs=2, max_agents=3, env_steps=60,
                                              observation="coordinates"), env_options=TINY, seed=0)
    assert result.spec["input_shape"] == [6] and result.updates
    with pytest.raises(ValueError, match="observation"):
        GPLConfig(observation="pixels")


def test_every_loader_is_also_told_the_whole_level_of_the_food_it_loaded() -> None:
    world = OpenForaging(3, {"field_size": 5, "food_count": 4, "max_steps": 60}, np.random.default_rng(0),
                         min_agents=3)
    rng = np.random.default_rng(1)
    single_loads = shared = 0
    for episode in range(40):
        world.reset(episode)
        done = False
        while not done:
            before = world.env.lbf.field.copy()
            food, full, terminated, truncated = world.step(rng.choice([0, 1, 2, 3, 4, 5, 5, 5], size=3))
            done = terminated or truncated
            assert np.array_equal(full > 0, food > 0) and (full >= food - 1e-9).all()
            eaten = before[(before > 0) & (world.env.lbf.field == 0)]
            if len(eaten) == 1:  # one food went: its loaders' shares add up to its level
                single_loads += 1
                assert food.sum() == pytest.approx(eaten[0])
                assert (full[food > 0] == eaten[0]).all()
                shared += int((food > 0).sum() > 1)
    assert single_loads >= 20 and shared >= 1
    config = GPLConfig(team_reward=False, full_food=True)
    paid = world.reward(config, np.array([0.5, 1.0, 0.0]), np.array([2.0, 2.0, 0.0]))
    assert paid == pytest.approx(2.0 - world.step_penalty)
    assert world.reward(replace(config, full_food=False), np.array([0.5, 1.0, 0.0]),
                        np.array([2.0, 2.0, 0.0])) == pytest.approx(0.5 - world.step_penalty)
    assert world.reward(replace(config, team_reward=True), np.array([0.5, 1.0, 0.0]),
                        np.array([2.0, 2.0, 0.0])) == pytest.approx(1.5 - world.step_penalty)


def test_teammates_act_in_one_batch_and_the_learner_only_when_asked() -> None:
    mate = _teammate()
    views = np.random.default_rng(0).random((3, 4, 4, 5, 5), dtype=np.float32)
    mask = np.array([[1, 1, 0, 1], [1, 0, 0, 0], [1, 1, 1, 1]], dtype=bool)
    actions = teammate_actions(mate, views, mask, np.random.default_rng(2))
    assert not actions[~mask].any() and not actions[:, 0].any()
    # Each present teammate's action is drawn from its own view's policy: a view whose policy puts
    # all its mass on one action always gets that action.
    tensors = {k: np.array(v) for k, v in init_tensors(mate.spec, 0).items()}
    tensors["policy.output.weight"][:] = 0.0
    tensors["policy.output.bias"][:] = [0, 0, 0, 30.0, 0, 0]
    sure = FastNetwork(mate.spec, tensors)
    actions = teammate_actions(sure, views, mask, np.random.default_rng(2), learner=True)
    assert (actions[mask] == 3).all() and not actions[~mask].any()


def test_a_budget_in_env_steps_stops_there_and_anneals_epsilon_over_it() -> None:
    config = GPLConfig(**SMALL_NET, parallel_envs=4, max_agents=2, env_steps=600, update_every=2,
                       epsilon_fraction=0.5)
    result = train_gpl(_teammate(), config, env_options=TINY, seed=0)
    assert 600 <= result.env_steps < 604  # the last step of every parallel episode
    eps = [(u["env_steps"], u["epsilon"]) for u in result.updates]
    assert eps[0][1] > 0.9 and eps[-1][1] == pytest.approx(config.epsilon_end)
    # ε is the end value from half the budget (300 env steps) on, and above it before.
    assert all(e == pytest.approx(0.05) for steps, e in eps if steps >= 300)
    assert all(e > 0.06 for steps, e in eps if steps < 280)
    with pytest.raises(ValueError, match="budget"):
        train_gpl(_teammate(), GPLConfig(**SMALL_NET), env_options=TINY, seed=0)


def test_greedy_evaluations_during_training_change_nothing_else() -> None:
    base = GPLConfig(**SMALL_NET, parallel_envs=2, max_agents=2, env_steps=300, update_every=2)
    plain = train_gpl(_teammate(), base, env_options=TINY, seed=3)
    config = GPLConfig(**{**base.as_dict(), "eval_every": 100, "eval_episodes": 3})
    watched = train_gpl(_teammate(), config, env_options=TINY, seed=3)
    assert [e["env_steps"] for e in watched.evaluations] == [100.0, 200.0, 300.0]
    assert all(np.isfinite(e["greedy_return"]) for e in watched.evaluations)
    assert not plain.evaluations and plain.returns == watched.returns
    a, b = plain.tensors(), watched.tensors()
    assert all(np.array_equal(a[k], b[k]) for k in a)


def test_open_returns_plays_fixed_teams_and_both_baselines() -> None:
    mate = _teammate()
    config = GPLConfig(**SMALL_NET, max_agents=3, leave_probability=0.2, enter_probability=0.2)
    one = open_returns(None, mate, config, env_options=TINY, episodes=12, seed=1, agents=1)
    again = open_returns(None, mate, config, env_options=TINY, episodes=12, seed=1, agents=1)
    task = open_returns(None, mate, config, env_options=TINY, episodes=12, seed=1, agents=1,
                        baseline="task")
    assert one == again and one != task and len(one) == 12
    # Alone (nobody enters, though config's teammates would): the team's food is the learner's.
    own = open_returns(None, mate, replace(config, team_reward=False), env_options=TINY, episodes=12,
                       seed=1, agents=1)
    assert own == one
    team = open_returns(None, mate, config, env_options=TINY, episodes=12, seed=1)
    mine = open_returns(None, mate, replace(config, team_reward=False), env_options=TINY, episodes=12,
                        seed=1)
    assert sum(team) > sum(mine)  # in open teams the others load food too
    gpl = open_returns(_network(), mate, config, env_options=TINY, episodes=4, seed=1, agents=3)
    assert len(gpl) == 4
    # Another policy for the learner (the joint learner's place): one that always stands still,
    # alone, never loads, so each episode runs all 25 steps and pays only the step penalty.
    tensors = {k: np.array(v) for k, v in init_tensors(mate.spec, 0).items()}
    tensors["policy.output.weight"][:] = 0.0
    tensors["policy.output.bias"][:] = [30.0, 0, 0, 0, 0, 0]
    still = FastNetwork(mate.spec, tensors)
    own, food = open_episodes(None, mate, config, env_options=TINY, episodes=5, seed=1, agents=1,
                              learner_policy=still)
    penalty = OpenForaging(1, TINY, np.random.default_rng(0)).step_penalty
    assert own == pytest.approx([-25 * penalty] * 5) and food == [0.0] * 5
    with pytest.raises(ValueError, match="baseline"):
        open_returns(None, mate, config, env_options=TINY, episodes=2, seed=1, baseline="oracle")


# -- learning ------------------------------------------------------------------------------------


def test_a_tiny_run_learns_on_a_tiny_field() -> None:
    mate = _teammate()
    trained = train_gpl(mate, LEARNING, env_options=TINY, episodes=3000, seed=0).network
    gpl = float(np.mean(open_returns(trained, mate, LEARNING, env_options=TINY, episodes=60, seed=5)))
    untrained = float(np.mean(open_returns(_network(seed=1), mate, LEARNING, env_options=TINY,
                                           episodes=60, seed=5)))
    random = float(np.mean(open_returns(None, mate, LEARNING, env_options=TINY, episodes=60, seed=5)))
    # One food of level 1 on a 5×5 field: a learner that goes and loads it gets ~1 per episode.
    assert gpl > max(random, untrained) + 0.2, (gpl, random, untrained)


def test_the_same_seed_gives_the_same_weights() -> None:
    config = GPLConfig(**SMALL_NET, parallel_envs=2, max_agents=3, leave_probability=0.05,
                       enter_probability=0.1)
    a = train_gpl(_teammate(), config, env_options=TINY, episodes=6, seed=4)
    b = train_gpl(_teammate(), config, env_options=TINY, episodes=6, seed=4)
    c = train_gpl(_teammate(), config, env_options=TINY, episodes=6, seed=5)
    ta, tb, tc = a.tensors(), b.tensors(), c.tensors()
    assert a.updates and ta.keys() == tb.keys()
    assert all(np.array_equal(ta[k], tb[k]) for k in ta)
    assert a.returns == b.returns
    assert any(not np.array_equal(ta[k], tc[k]) for k in ta)


# -- storage and evaluation ----------------------------------------------------------------------


def _store(tmp_path: Path, field: int) -> PolicyStore:
    store = PolicyStore.open(f"sqlite:///{tmp_path}/s.sqlite", f"{tmp_path}/art", check_schema=False)
    store.upgrade()
    view = [4, field, field]
    store.register_environment("foraging", {"task": view, "interaction": view,
                                            "goal_inference": [3, *view]}, 6, ["collect_food"], {},
                               actor="test")
    return store


def test_a_stored_gpl_policy_loads_back_with_identical_q_values(tmp_path: Path) -> None:
    store = _store(tmp_path, 5)
    net = _network(seed=2)
    spec = gpl_spec((4, 5, 5), 6, GPLConfig(**SMALL_NET))
    tensors = {k: v.numpy() for k, v in net.state_dict_for_artifact().items()}
    assert set(tensors) == set(expected_tensors(parse_spec(spec)))
    version = store.register("foraging", "gpl", "collect_food", encode_safetensors(tensors), spec,
                             actor="test", aliases=["production"])
    loaded = store.load("foraging/gpl/collect_food:production")
    again = load_network(loaded.version.spec, loaded.tensors)
    obs, mask = torch.rand(2, 3, 4, 5, 5), torch.tensor([[True, True, False], [True, True, True]])
    with torch.no_grad():
        q1 = net.eval()(obs, mask, net.initial_state(2, 3))[0].q
        q2 = again(obs, mask, again.initial_state(2, 3))[0].q
    assert torch.equal(q1, q2)
    assert version.policy.kind.value == "gpl"
    store.close()


def test_gpl_specs_are_checked() -> None:
    spec = gpl_spec((4, 5, 5), 6, GPLConfig(**SMALL_NET))
    parsed = parse_spec(spec)
    assert parsed.to_json() == parse_spec(parsed.to_json()).to_json()
    bad = {**spec, "networks": {"policy": spec["networks"]["q"]}}
    with pytest.raises(InvalidInputError, match="network 'q'"):
        parse_spec(bad)
    q = {k: v for k, v in spec["networks"]["q"].items() if k != "pair_rank"}
    missing = {**spec, "networks": {"q": q}}
    with pytest.raises(InvalidInputError, match="pair_rank"):
        parse_spec(missing)
    with pytest.raises(InvalidInputError, match=r"trainer\.gpl"):
        build_module(parsed)


@pytest.mark.parametrize("reads", [(4, 8, 8), (15,)])  # the grid, or 4 foods' coordinates
def test_the_gpl_method_evaluates_with_five_agents(tmp_path: Path, reads: tuple[int, ...]) -> None:
    store = _store(tmp_path, 8)
    task = parse_spec(paper_spec("task", [4, 8, 8], action_count=6))
    store.register("foraging", "task", "collect_food", encode_safetensors(init_tensors(task, 0)),
                   task.to_json(), actor="test", aliases=["production"])
    net = _network(reads)
    tensors = {k: v.numpy() for k, v in net.state_dict_for_artifact().items()}
    store.register("foraging", "gpl", "collect_food", encode_safetensors(tensors),
                   gpl_spec(reads, 6, GPLConfig(**SMALL_NET)), actor="test", aliases=["production"])
    scenario = Scenario("foraging", 5, (("collect_food",) * 5,), {"max_steps": 15})
    results = evaluate(store, scenario, methods=["gpl"], episodes=3, seeds=[0, 1], batch=2)
    assert [r.method for r in results] == ["gpl"] * 6
    assert all(1 <= r.steps <= 15 for r in results)
    if len(reads) == 1:  # coordinates of 4 foods do not fit a field of 3
        fewer = Scenario("foraging", 5, (("collect_food",) * 5,), {"max_steps": 15, "food_count": 3})
        with pytest.raises(ValueError, match=r"reads 15 coordinates.*3 foods"):
            evaluate(store, fewer, methods=["gpl"], episodes=1, seeds=[0], batch=1)
        bad = gpl_spec(reads, 5, GPLConfig(**SMALL_NET))  # only the outputs are checked: still
        with pytest.raises(InvalidInputError, match="outputs 5"):
            store.register("foraging", "gpl", "collect_food", encode_safetensors(tensors), bad,
                           actor="test")
    store.close()


def test_gpl_actor_keeps_one_history_per_episode() -> None:
    net = _network()
    actor = GPLActor(net, episodes=3, slots=2)
    views = np.random.default_rng(0).random((2, 2, 4, 5, 5)).astype(np.float32)
    mask = np.ones((2, 2), dtype=bool)
    actor.act([0, 2], views, mask)
    assert float(actor.state[0][1].abs().sum()) == 0.0  # row 1 not stepped
    assert float(actor.state[0][0].abs().sum()) > 0.0


def test_a_plan_trains_gpl_beside_its_task_policy_and_skips_it_when_rerun(tmp_path: Path) -> None:
    raw = {"name": "gpl-tiny", "env": "foraging", "env_options": {"max_steps": 10},
           "ppo": {"rollout_steps": 100, "buffer_size": 200, "update_epochs": 1},
           "task": {"episodes": 4, "env_options": {"n_agents": 1}},
           "gpl": {"gpl": {**{k: list(v) if isinstance(v, tuple) else v for k, v in SMALL_NET.items()},
                           "parallel_envs": 2, "env_steps": 40}}}  # a budget in env steps alone
    plan = parse_plan(raw)
    assert [j.id for j in plan.jobs] == ["task/collect_food/seed0", "gpl/collect_food/seed0"]
    assert plan.job("gpl/collect_food/seed0").episodes == 0
    url, root = f"sqlite:///{tmp_path}/p.sqlite", f"{tmp_path}/art"
    store = PolicyStore.open(url, root, check_schema=False)
    store.upgrade()
    store.close()
    first = run_plan(plan, database_url=url, artifact_root=root, executor=InlineExecutor(),
                     out_dir=tmp_path)
    assert first.ok and set(first.trained) == {j.id for j in plan.jobs}
    again = run_plan(plan, database_url=url, artifact_root=root, executor=InlineExecutor(),
                     out_dir=tmp_path)
    assert again.skipped == first.trained and not again.trained
    store = PolicyStore.open(url, root)
    version = store.get_version(first.trained["gpl/collect_food/seed0"])
    assert version.trained_against == (first.trained["task/collect_food/seed0"],)
    cost = version.metadata["training_cost"]
    assert cost["episodes"] == 4 and 40 <= cost["env_steps"] < 42 and cost["wall_time_s"] > 0
    assert version.metadata["budget"] == {"episodes": 0, "env_steps": 40}
    assert version.metadata["curves"]["episode_return"]
    store.close()
    with pytest.raises(ValueError, match="unknown gpl setting"):
        parse_plan(raw | {"gpl": {"episodes": 4, "gpl": {"nonsense": 1}}})
    with pytest.raises(ValueError, match=r"\[gpl\]\.episodes must be a positive integer"):
        parse_plan(raw | {"gpl": {"gpl": {"parallel_envs": 2}}})  # no budget at all


def test_the_paper_evaluation_plays_gpl_where_every_training_seed_has_one(tmp_path: Path) -> None:
    """Fig. 10's LBF panel: GPL is measured beside blending only when each training seed has a GPL
    version; otherwise the figures file says which seed lacks it."""
    from trainer.evaluate import alias_training_seeds, evaluate_training_seeds
    from trainer.results import SCENARIOS, available_methods

    store = _store(tmp_path, 8)
    task = parse_spec(paper_spec("task", [4, 8, 8], action_count=6))
    gpl = gpl_spec((4, 8, 8), 6, GPLConfig(**SMALL_NET))
    for seed in (0, 1):
        meta = {"seed": seed, "plan": {"name": "foraging"}}
        store.register("foraging", "task", "collect_food", encode_safetensors(init_tensors(task, seed)),
                       task.to_json(), actor="test", metadata=meta)
    tensors = {k: v.numpy() for k, v in _network((4, 8, 8)).state_dict_for_artifact().items()}
    store.register("foraging", "gpl", "collect_food", encode_safetensors(tensors), gpl, actor="test",
                   metadata={"seed": 0, "plan": {"name": "foraging"}})
    assert alias_training_seeds(store, "foraging") == [0, 1]
    spec = SCENARIOS["foraging-5"]
    methods, missing = available_methods(store, spec, [0, 1])
    assert methods == ["task"]
    assert "foraging/gpl/collect_food has no version of training seed 1" in missing["gpl"]
    store.register("foraging", "gpl", "collect_food", encode_safetensors(tensors), gpl, actor="test",
                   metadata={"seed": 1, "plan": {"name": "foraging"}})
    alias_training_seeds(store, "foraging")
    assert "gpl" in available_methods(store, spec, [0, 1])[0]
    scenario = Scenario("foraging", 5, spec.combinations, {"max_steps": 20})
    results = evaluate_training_seeds(store, scenario, [0, 1], methods=["gpl"], setups=1)
    assert [(r.method, r.seed, r.partner_seed) for r in results] == [("gpl", 0, 1), ("gpl", 1, 0)]
    assert all(0 < r.steps <= 20 for r in results)
    store.close()
