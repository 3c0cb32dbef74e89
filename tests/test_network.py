"""SCRIMPNet: shapes, presets, the comm block's permutation behaviour and masking, and learned messages."""

from __future__ import annotations

import pytest
import torch

from scrimp_runtime.errors import ScrimpError
from training.network import PRESETS, Comm, NetworkConfig, SCRIMPNet, count_parameters, network_config

torch.manual_seed(0)


def test_paper_preset_has_the_authors_size():
    # docs/method.md: "about 8.9 M parameters"
    assert 8.8e6 < count_parameters(SCRIMPNet(PRESETS["paper"])) < 9.0e6


@pytest.mark.parametrize("preset", sorted(PRESETS))
@pytest.mark.parametrize("n", [1, 3, 8])
@pytest.mark.parametrize("fov", [3, 5, 7])
def test_shapes_for_several_team_sizes_and_fovs(preset, n, fov):
    config = network_config(preset, fov=fov)
    net = SCRIMPNet(config)
    h, c, m = net.initial_state(2 * n)
    out = net.step(torch.rand(2 * n, 8, fov, fov), torch.rand(2 * n, 7), h, c, m, torch.arange(n).repeat(2), n)
    logits, value_ex, value_in, blocking, message, h_next, c_next, feat, fused = out
    assert logits.shape == (2 * n, 5)
    assert value_ex.shape == value_in.shape == blocking.shape == (2 * n,)
    assert message.shape == fused.shape == (2 * n, config.message_size)
    assert h_next.shape == c_next.shape == (2 * n, config.lstm_size)
    assert feat.shape == (2 * n, config.feature_size)
    assert torch.all((blocking > 0) & (blocking < 1))


def comm_inputs(n=6, size=None):
    config = network_config("compact")
    comm = Comm(config).eval()
    messages = torch.randn(n, config.message_size)
    index = torch.randperm(20)[:n]
    return comm, messages, index


def test_comm_is_permutation_equivariant_with_indices():
    comm, messages, index = comm_inputs()
    perm = torch.randperm(len(index))
    with torch.no_grad():
        out = comm(messages, index)
        permuted = comm(messages[perm], index[perm])
    torch.testing.assert_close(permuted, out[perm], rtol=1e-5, atol=1e-5)


def test_comm_depends_on_agent_index():
    comm, messages, index = comm_inputs()
    with torch.no_grad():
        a = comm(messages, index)
        b = comm(messages, index + 1)
    assert not torch.allclose(a, b)


def test_comm_mask_cuts_attention_beyond_the_radius():
    comm, messages, index = comm_inputs(n=4)
    alone = torch.eye(4, dtype=torch.bool)  # everyone may only attend to itself
    changed = messages.clone()
    changed[1:] = torch.randn(3, messages.shape[1])
    with torch.no_grad():
        a = comm(messages, index, alone)
        b = comm(changed, index, alone)
        full_a = comm(messages, index)
        full_b = comm(changed, index)
    torch.testing.assert_close(a[0], b[0])  # agent 0 hears nobody: the others' messages do not matter
    assert not torch.allclose(full_a[0], full_b[0])  # without the mask they do


def test_comm_batches_worlds_independently():
    comm, messages, index = comm_inputs(n=4)
    other = torch.randn_like(messages)
    with torch.no_grad():
        batched = comm(torch.stack([messages, other]), torch.stack([index, index]))
        single = comm(messages, index)
    torch.testing.assert_close(batched[0], single, rtol=1e-5, atol=1e-5)


def test_message_layer_learns_through_the_next_step():
    """The loss at t+1 reaches the message head of t (the authors' code never trains it)."""
    config = network_config("compact")
    net = SCRIMPNet(config)
    n = 4
    h, c, m = net.initial_state(n)
    index = torch.arange(n)
    obs, vec = torch.rand(n, 8, 3, 3), torch.rand(n, 7)
    *_, message, h, c, _, _ = net.step(obs, vec, h, c, m, index, n)
    logits, *_ = net.step(obs, vec, h, c, message, index, n)
    loss = torch.nn.functional.cross_entropy(logits, torch.tensor([1, 2, 3, 4]))
    before = net.heads.message.weight.detach().clone()
    optimizer = torch.optim.SGD(net.parameters(), lr=0.5)
    loss.backward()
    assert net.heads.message.weight.grad is not None and net.heads.message.weight.grad.abs().sum() > 0
    optimizer.step()
    assert not torch.equal(before, net.heads.message.weight)


def test_bad_config_is_refused():
    with pytest.raises(ScrimpError, match="fov"):
        NetworkConfig(fov=4)
    with pytest.raises(ScrimpError, match="lstm_size"):
        NetworkConfig(lstm_size=0)
    with pytest.raises(ScrimpError, match="unknown network preset"):
        network_config("huge")
