"""Where dqn.py's time goes: the cost of each piece of a step, and of the alternatives that were measured.

    OMP_NUM_THREADS=1 python benchmark/profile_classic.py [--compile]

Times, on CartPole-v1's sizes (4 observations, 2 actions, 120-84 MLP, batch 128, one torch thread),
each piece in a tight loop (so best cases: inside the real loop the caches are colder) and then the
whole loop's pieces as dqn.py runs them, stepping a real env. Microseconds per call.
"""

import copy
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import dqn

torch.set_num_threads(1)


def per_call(fn, n=3000):
    for _ in range(n // 10):
        fn()
    start = time.perf_counter()
    for _ in range(n):
        fn()
    return (time.perf_counter() - start) / n * 1e6


def hand_written_td_update(q_network, target_network, optimizer, batch, gamma: float):
    """dqn.td_update with the 120-84 MLP's gradient written out instead of autograd (not used by
    dqn.py: it shows what autograd's bookkeeping costs). The same gradients, bit for bit (checked below)."""
    obs, actions, rewards, next_obs, dones = batch
    with torch.no_grad():
        linears = [layer for layer in q_network.layers if isinstance(layer, torch.nn.Linear)]
        (w1, b1), (w2, b2), (w3, b3) = [(layer.weight, layer.bias) for layer in linears]
        td_target = rewards + gamma * target_network(next_obs).max(dim=1).values * (1 - dones)
        h1 = torch.relu(torch.addmm(b1, obs, w1.t()))
        h2 = torch.relu(torch.addmm(b2, h1, w2.t()))
        out = torch.addmm(b3, h2, w3.t())
        d = (2.0 / len(obs)) * (out.gather(1, actions.unsqueeze(1)).squeeze(1) - td_target)  # d(MSE)/dQ(s,a)
        d_out = torch.zeros_like(out).scatter_(1, actions.unsqueeze(1), d.unsqueeze(1))
        w3.grad, b3.grad = d_out.t() @ h2, d_out.sum(0)
        d_h2 = (d_out @ w3) * (h2 > 0)
        w2.grad, b2.grad = d_h2.t() @ h1, d_h2.sum(0)
        d_h1 = (d_h2 @ w2) * (h1 > 0)
        w1.grad, b1.grad = d_h1.t() @ obs, d_h1.sum(0)
    optimizer.step()


def numpy_views(q):
    """Numpy views of the MLP's weights, made once: they see every optimizer step."""
    return [
        (layer.weight.detach().numpy(), layer.bias.detach().numpy())
        for layer in q.layers
        if isinstance(layer, torch.nn.Linear)
    ]


def numpy_greedy(views, obs):
    """argmax_a Q(obs, a) in numpy on views of the MLP's weights: the acting path dqn.py had on a CPU before its
    acting went through QNetwork's forward (measured here as the alternative)."""
    *hidden, (weight, bias) = views
    x = obs
    for hidden_weight, hidden_bias in hidden:
        x = np.maximum(x @ hidden_weight.T + hidden_bias, 0)
    return (x @ weight.T + bias).argmax(axis=1)


def f_linear_forward(q, x):
    """The MLP's forward as F.linear on its weights, without nn.Module calls (dqn.py's form before)."""
    linears = [layer for layer in q.layers if isinstance(layer, torch.nn.Linear)]
    for layer in linears[:-1]:
        x = torch.relu(torch.nn.functional.linear(x, layer.weight, layer.bias))
    return torch.nn.functional.linear(x, linears[-1].weight, linears[-1].bias)


def main():
    args = dqn.Args()
    q, target = dqn.QNetwork(4, 2, args.hidden_sizes), dqn.QNetwork(4, 2, args.hidden_sizes)
    sequential = torch.nn.Sequential(
        torch.nn.Linear(4, 120), torch.nn.ReLU(), torch.nn.Linear(120, 84), torch.nn.ReLU(), torch.nn.Linear(84, 2)
    )
    obs = np.random.default_rng(0).standard_normal((1, 4)).astype(np.float32)
    with torch.no_grad():
        print(
            f"forward, 1 observation, nn.Sequential of modules: {per_call(lambda: sequential(torch.from_numpy(obs))):7.1f} µs"
        )
        linear = per_call(lambda: f_linear_forward(q, torch.from_numpy(obs)))
        print(f"forward, 1 observation, F.linear on the weights:  {linear:7.1f} µs")
        print(f"forward, 1 observation, dqn.QNetwork:             {per_call(lambda: q(torch.from_numpy(obs))):7.1f} µs")
    views = numpy_views(q)
    print(f"greedy action in numpy (dqn.py's before):          {per_call(lambda: numpy_greedy(views, obs)):7.1f} µs")
    acting_rng = np.random.default_rng(0)
    acting = per_call(lambda: dqn.select_actions(q, obs, 0.0, 2, acting_rng, torch.device("cpu")))
    print(f"greedy action, dqn.select_actions at ε = 0:        {acting:7.1f} µs")

    memory = dqn.ReplayBuffer(args.buffer_size, (4,), torch.device("cpu"))
    rng = np.random.default_rng(0)
    for _ in range(100):
        memory.add(
            rng.standard_normal((100, 4), np.float32),
            rng.integers(2, size=100),
            np.ones(100, np.float32),
            rng.standard_normal((100, 4), np.float32),
            np.zeros(100, np.float32),
            np.zeros(100, bool),
        )
    batch = memory.sample(args.batch_size, rng)
    print(
        f"replay sample of {args.batch_size}:                            {per_call(lambda: memory.sample(128, rng)):7.1f} µs"
    )
    for name, kwargs in (
        ("Adam", {}),
        ("Adam(foreach=True)", {"foreach": True}),
        ("Adam(fused=True), dqn.py", {"fused": True}),
    ):
        optimizer = torch.optim.Adam(q.parameters(), lr=args.learning_rate, **kwargs)
        print(
            f"gradient step, {name:<25}: {per_call(lambda: dqn.td_update(q, target, optimizer, batch, 0.99, False), 1000):7.1f} µs"
        )
    hand = copy.deepcopy(q)
    hand_optimizer = torch.optim.Adam(hand.parameters(), lr=args.learning_rate, fused=True)
    dqn.td_update(q, target, optimizer, batch, 0.99, False)
    hand_written_td_update(hand, target, hand_optimizer, batch, 0.99)
    assert all(torch.equal(a.grad, b.grad) for a, b in zip(q.parameters(), hand.parameters()))
    print(
        f"gradient step, fused, hand-written gradient: "
        f"{per_call(lambda: hand_written_td_update(hand, target, hand_optimizer, batch, 0.99), 1000):7.1f} µs"
    )
    torch.set_num_threads(2)
    print(
        f"gradient step, fused, two torch threads    : {per_call(lambda: dqn.td_update(q, target, optimizer, batch, 0.99, False), 1000):7.1f} µs"
    )
    torch.set_num_threads(1)
    if "--compile" in sys.argv:  # slow: compiles with the C++ toolchain
        compiled = torch.compile(dqn.td_update)
        start = time.perf_counter()
        compiled(q, target, optimizer, batch, 0.99, False)
        print(f"torch.compile(td_update): first call (compiling) {time.perf_counter() - start:.1f} s")
        print(
            f"gradient step, fused, compiled            : {per_call(lambda: compiled(q, target, optimizer, batch, 0.99, False), 1000):7.1f} µs"
        )

    # the pieces as the loop runs them: acting at ε = 0.05, a real vector env, storing, a gradient step every 10;
    # twice, acting with the numpy forward dqn.py uses on a CPU and with the torch one, alternately
    def torch_greedy(obs):
        with torch.no_grad():
            return q(torch.from_numpy(obs)).argmax(dim=1).numpy()

    envs = dqn.make_envs(args, "profile", 1)
    optimizer = torch.optim.Adam(q.parameters(), lr=args.learning_rate, fused=True)
    obs, _ = envs.reset(seed=1)
    autoreset = np.zeros(1, dtype=bool)
    spent = {"numpy": np.zeros(4), "torch": np.zeros(4)}
    n = 5000
    for _ in range(4):
        for name, greedy in (("numpy", lambda obs: numpy_greedy(views, obs)), ("torch", torch_greedy)):
            for step in range(1, n + 1):
                t0 = time.perf_counter()
                actions = greedy(obs) if rng.random() >= 0.05 else rng.integers(2, size=1)
                t1 = time.perf_counter()
                next_obs, rewards, terminations, truncations, infos = envs.step(actions)
                t2 = time.perf_counter()
                memory.add(obs, actions, rewards, next_obs, terminations, autoreset)  # as dqn.py: reset steps left out
                autoreset, obs = terminations | truncations, next_obs
                t3 = time.perf_counter()
                if step % 10 == 0:
                    dqn.td_update(q, target, optimizer, memory.sample(128, rng), 0.99, False)
                spent[name] += [t1 - t0, t2 - t1, t3 - t2, time.perf_counter() - t3]
    for name, times in spent.items():
        times = times / (4 * n) * 1e6
        print(
            f"in the loop, acting in {name}, per environment step: act {times[0]:.1f} µs, env step {times[1]:.1f} µs, "
            f"store {times[2]:.1f} µs, learn {times[3]:.1f} µs (a gradient step per 10): {times.sum():.1f} µs"
        )


if __name__ == "__main__":
    main()
