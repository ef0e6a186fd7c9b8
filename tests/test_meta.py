"""MAML (learn2learn) and Reptile inner loops on tiny networks and a fixed tiny episode."""

import learn2learn as l2l
import pytest
import torch
from torch import nn
from torch.func import functional_call

from lfo.meta import maml_adapt, masked_cross_entropy, reptile_adapt, reptile_meta_loss




class TinySnippetNet(nn.Module):
    """Snippets classified independently, with batch-statistics BatchNorm like the paper's CNN."""

    def __init__(self, in_dim=6, hidden=16, n_way=2):
        super().__init__()
        self.backbone = nn.Sequential(
            nn.Linear(in_dim, hidden), nn.BatchNorm1d(hidden, track_running_stats=False), nn.Tanh()
        )
        self.head = nn.Linear(hidden, n_way)

    def forward(self, x):
        return self.head(self.backbone(x))


class TinySequenceNet(nn.Module):
    """One video as one sequence, like the ActivityNet GRU."""

    def __init__(self, in_dim=6, hidden=8, n_way=2):
        super().__init__()
        self.backbone = nn.GRU(in_dim, hidden, batch_first=True)
        self.head = nn.Linear(hidden, n_way)

    def forward(self, x):
        out, _ = self.backbone(x.unsqueeze(0))
        return self.head(out.squeeze(0))


def _episode(seed=0, n=10, in_dim=6, n_way=2):
    """Support and query videos whose labels depend on the inputs through a shared random map."""
    gen = torch.Generator().manual_seed(seed)
    mixing = torch.randn(in_dim, n_way, generator=gen)
    videos = []
    for _ in range(2):
        x = torch.randn(n, in_dim, generator=gen)
        y = (x @ mixing).argmax(1)
        videos.append((x, y, torch.ones(n, dtype=torch.bool)))
    return videos


def _net(cls=TinySnippetNet, seed=0):
    torch.manual_seed(seed)
    return cls()


def _maml_query_loss(maml, support, query, steps=3, first_order=None):
    learner, _ = maml_adapt(maml, *support, steps=steps, first_order=first_order)
    return masked_cross_entropy(learner(query[0]), query[1], query[2])


def test_masked_cross_entropy_ignores_none_labels_and_padding():
    logits = torch.tensor([[2.0, 0.0], [0.0, 2.0], [5.0, -5.0], [5.0, -5.0]])
    labels = torch.tensor([0, 1, -1, 1])
    mask = torch.tensor([True, True, True, False])
    expected = nn.functional.cross_entropy(logits[:2], labels[:2])
    assert masked_cross_entropy(logits, labels, mask) == pytest.approx(expected.item())


def test_masked_cross_entropy_with_nothing_labelled_is_a_differentiable_zero():
    logits = torch.randn(3, 2, requires_grad=True)
    loss = masked_cross_entropy(logits, torch.full((3,), -1), torch.ones(3, dtype=torch.bool))
    loss.backward()
    assert loss.item() == 0.0 and torch.equal(logits.grad, torch.zeros(3, 2))


def test_maml_adaptation_lowers_the_support_loss_and_leaves_the_meta_net_alone():
    net = _net()
    before = [p.detach().clone() for p in net.parameters()]
    support, _ = _episode()
    maml = l2l.algorithms.MAML(net, lr=0.5)
    learner, loss_before = maml_adapt(maml, *support, steps=5)
    assert masked_cross_entropy(learner(support[0]), support[1]) < loss_before
    assert all(torch.equal(a, b) for a, b in zip(before, net.parameters()))


def test_a_maml_step_lowers_the_query_loss_on_a_fixed_episode():
    net = _net()
    support, query = _episode()
    maml = l2l.algorithms.MAML(net, lr=0.1)
    outer = torch.optim.SGD(maml.parameters(), lr=0.05)
    loss_before = _maml_query_loss(maml, support, query)
    with torch.no_grad():
        unadapted = masked_cross_entropy(net(query[0]), query[1])
    assert loss_before < unadapted - 1e-3  # the outer loss is the adapted clone's, and the demo helps
    outer.zero_grad()
    loss_before.backward()
    outer.step()
    loss_after = _maml_query_loss(maml, support, query)
    assert loss_after < loss_before - 1e-4


def _meta_gradients(first_order, cls=TinySnippetNet):
    net = _net(cls)
    support, query = _episode()
    maml = l2l.algorithms.MAML(net, lr=0.3, first_order=first_order)
    _maml_query_loss(maml, support, query).backward()
    return net, [p.grad.clone() for p in net.parameters()]


def test_second_order_gradients_match_an_explicit_computation_and_differ_from_first_order():
    net, second = _meta_gradients(first_order=False)
    _, first = _meta_gradients(first_order=True)
    assert not all(torch.allclose(a, b, atol=1e-6) for a, b in zip(second, first))

    # the exact meta-gradient of L_query(theta - alpha * grad L_support(theta)), three steps
    support, query = _episode()
    theta = {name: p.detach().clone().requires_grad_() for name, p in net.named_parameters()}
    fast = dict(theta)
    for _ in range(3):
        loss = masked_cross_entropy(functional_call(net, fast, (support[0],)), support[1])
        grads = torch.autograd.grad(loss, list(fast.values()), create_graph=True)
        fast = {name: w - 0.3 * g for (name, w), g in zip(fast.items(), grads)}
    query_loss = masked_cross_entropy(functional_call(net, fast, (query[0],)), query[1])
    exact = torch.autograd.grad(query_loss, list(theta.values()))
    for ours, want in zip(second, exact):
        torch.testing.assert_close(ours, want, rtol=1e-4, atol=1e-6)


def test_second_order_maml_through_a_gru():
    _, second = _meta_gradients(first_order=False, cls=TinySequenceNet)
    _, first = _meta_gradients(first_order=True, cls=TinySequenceNet)
    assert all(torch.isfinite(g).all() for g in second)
    assert not all(torch.allclose(a, b, atol=1e-6) for a, b in zip(second, first))


@pytest.mark.parametrize("inner_optimizer", ["sgd", "adam"])
@pytest.mark.parametrize("cls", [TinySnippetNet, TinySequenceNet])
def test_reptile_adaptation_trains_a_copy_and_leaves_the_net_alone(cls, inner_optimizer):
    net = _net(cls)
    before = [p.detach().clone() for p in net.parameters()]
    episode = _episode()
    adapted, loss_before = reptile_adapt(net, episode, steps=10, lr=0.05, optimizer=inner_optimizer)
    total = sum(masked_cross_entropy(adapted(x), y, m) for x, y, m in episode) / 2
    assert total < loss_before
    assert all(torch.equal(a, b) for a, b in zip(before, net.parameters()))
    assert all(p.grad is None for p in net.parameters())


def test_a_reptile_step_moves_the_weights_toward_the_adapted_weights():
    net = _net()
    episodes = [_episode(seed) for seed in (0, 1)]
    adapted = [reptile_adapt(net, episode, steps=5, lr=0.1)[0] for episode in episodes]
    old = [p.detach().clone() for p in net.parameters()]
    target = [torch.stack(ws).mean(0).detach() for ws in zip(*[a.parameters() for a in adapted])]

    outer = torch.optim.SGD(net.parameters(), lr=0.25)
    outer.zero_grad()
    reptile_meta_loss(net, adapted).backward()
    for p, theta, theta_adapted in zip(net.parameters(), old, target):
        torch.testing.assert_close(p.grad, theta - theta_adapted)  # the Reptile direction
    outer.step()

    for p, theta, theta_adapted in zip(net.parameters(), old, target):
        torch.testing.assert_close(p.detach(), theta + 0.25 * (theta_adapted - theta))
    distance_before = sum((t - a).pow(2).sum() for t, a in zip(old, target))
    distance_after = sum((p.detach() - a).pow(2).sum() for p, a in zip(net.parameters(), target))
    assert distance_after < distance_before


def test_reptile_rejects_an_unknown_inner_optimizer():
    with pytest.raises(ValueError, match="sgd"):
        reptile_adapt(_net(), _episode(), steps=1, lr=0.1, optimizer="lbfgs")


def test_adaptation_works_inside_no_grad_as_in_evaluation_loops():
    net = _net()
    support, query = _episode()
    with torch.no_grad():
        learner, _ = maml_adapt(l2l.algorithms.MAML(net, lr=0.5), *support, steps=3, first_order=True)
        adapted, _ = reptile_adapt(net, [support], steps=3, lr=0.5)
    with torch.no_grad():
        plain = masked_cross_entropy(net(support[0]), support[1])
        assert masked_cross_entropy(learner(support[0]), support[1]) < plain
        assert masked_cross_entropy(adapted(support[0]), support[1]) < plain
