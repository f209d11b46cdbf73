"""The one-pass C attention quantizers (biloc_core/binary/_attnquant.c) against their torch references (float32)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from biloc_core.binary import quantizers as Q


def _probs(shape: tuple[int, ...], seed: int) -> torch.Tensor:
    g = torch.Generator().manual_seed(seed)
    return torch.softmax(torch.randn(*shape, generator=g) * 3, dim=-1)


def test_the_extension_is_built_and_taken():
    assert Q._attnquant is not None, "biloc_core.binary._attnquant is not built (make test / setup.py build_ext)"
    a = _probs((2, 3, 5, 7), 0)
    assert Q._native_ok(a, torch.tensor(0.1))
    assert not Q._native_ok(a.double(), torch.tensor(0.1))


@pytest.mark.parametrize("shape", [(2, 3, 5, 7), (1, 6, 33, 257), (4, 1, 1, 3)])
def test_one_bit_forward_is_bit_equal_and_gradients_match(shape):
    a = _probs(shape, 1)
    n = a.shape[-1]
    alpha = torch.tensor(1.0 / n, dtype=torch.float32)  # the threshold alpha / 2 falls inside the probabilities
    # exact ties q = 0.5, 1, 1.5 (round half to even; [0 <= q <= 1] inclusive)
    flat = a.view(-1)
    flat[:3] = torch.tensor([0.5, 1.0, 1.5]) * alpha
    a_ref = a.clone().requires_grad_(True)
    a_c = a.clone().requires_grad_(True)
    al_ref = alpha.clone().requires_grad_(True)
    al_c = alpha.clone().requires_grad_(True)
    y_ref = Q.bit_quant_forward_reference(a_ref, al_ref)
    y_c = Q.BitAttentionQuantizer.apply(a_c, al_c)
    assert torch.equal(y_ref, y_c)
    assert 0 < int((y_c > 0).sum()) < y_c.numel()
    g = torch.randn(shape, generator=torch.Generator().manual_seed(2))
    ga_ref, galpha_ref = Q.bit_quant_backward_reference(a, alpha, g)
    y_c.backward(g)
    assert torch.equal(a_c.grad, ga_ref)
    np.testing.assert_allclose(al_c.grad.item(), galpha_ref.item(), rtol=1e-5, atol=1e-5)
    assert al_c.grad.item() != 0.0


@pytest.mark.parametrize("shape", [(2, 4, 8, 9), (3, 2, 16, 65)])
def test_two_bit_forward_is_bit_equal_and_gradients_match(shape):
    a = _probs(shape, 3)
    heads = shape[1]
    alpha = torch.linspace(0.02, 0.2, heads).requires_grad_(True)
    zp = torch.linspace(-0.3, 0.2, heads).requires_grad_(True)
    a_ref = a.clone().requires_grad_(True)
    a_c = a.clone().requires_grad_(True)
    y_ref = Q.two_bit_quant_reference(a_ref, alpha, zp)
    y_c = Q._TwoBitQuant.apply(a_c, alpha, zp)
    assert torch.equal(y_ref, y_c)
    levels = torch.round(y_c / alpha.view(1, -1, 1, 1))
    assert set(levels.unique().tolist()) == {0.0, 1.0, 2.0, 3.0}
    g = torch.randn(shape, generator=torch.Generator().manual_seed(4))
    grads_ref = torch.autograd.grad(y_ref, (a_ref, alpha, zp), g)
    grads_c = torch.autograd.grad(y_c, (a_c, alpha, zp), g)
    np.testing.assert_allclose(grads_c[0].numpy(), grads_ref[0].numpy(), rtol=1e-5, atol=1e-6)
    for got, ref in zip(grads_c[1:], grads_ref[1:], strict=True):
        np.testing.assert_allclose(got.numpy(), ref.numpy(), rtol=1e-4, atol=1e-4 * float(ref.abs().max()))
        assert (got != 0).all()


def test_two_bit_module_takes_the_c_path_with_the_same_training_step():
    """The module (grad scaling, clamp of alpha, first-batch init) gives the reference's values and gradients."""
    torch.manual_seed(0)
    mod_c = Q.TwoBitAttentionQuantizer(4).train()
    mod_ref = Q.TwoBitAttentionQuantizer(4).train()
    a = _probs((2, 4, 7, 7), 5)
    y_c = mod_c(a)
    with torch.no_grad():
        mod_ref.alpha.copy_(mod_c.alpha)
        mod_ref.zero_point.copy_(mod_c.zero_point)
        mod_ref.initialized.fill_(True)
    g = mod_ref.num_heads / np.sqrt(a.numel() * mod_ref.levels_max)
    y_ref = Q.two_bit_quant_reference(
        a, Q._grad_scale(mod_ref.alpha, g).clamp_min(1e-5), Q._grad_scale(mod_ref.zero_point, g)
    )
    assert torch.equal(y_c, y_ref)
    (y_c * a).sum().backward()
    (y_ref * a).sum().backward()
    np.testing.assert_allclose(mod_c.alpha.grad.numpy(), mod_ref.alpha.grad.numpy(), rtol=1e-4, atol=1e-7)
    np.testing.assert_allclose(mod_c.zero_point.grad.numpy(), mod_ref.zero_point.grad.numpy(), rtol=1e-4, atol=1e-7)


def test_buffer_errors_are_typed():
    with pytest.raises(TypeError, match="float32"):
        Q._attnquant.bit_forward(np.zeros(4), 0.5, np.zeros(4, dtype=np.float32))
    f4 = np.zeros(4, dtype=np.float32)
    with pytest.raises(ValueError, match="grad_a: 12 bytes, expected 16"):
        Q._attnquant.bit_backward(f4, 0.5, f4, np.zeros(3, dtype=np.float32))
    with pytest.raises(TypeError, match="grad_zp"):
        Q._attnquant.two_backward(f4, 1, 4, f4[:1], f4[:1], f4, f4.copy(), np.zeros(1), np.zeros(2))
    with pytest.raises(ValueError, match="whole number"):
        Q._attnquant.two_forward(
            np.zeros(10, dtype=np.float32),
            3,
            4,
            np.ones(3, np.float32),
            np.zeros(3, np.float32),
            np.zeros(10, dtype=np.float32),
        )


@pytest.mark.parametrize("alpha", [1e-9, 3e-7, 0.7, 5.0])
def test_rounding_matches_torch_over_the_whole_range(alpha):
    """Half-way points, negatives and |a / alpha| beyond 2^22 (where the C rounding returns its input)."""
    g = torch.Generator().manual_seed(7)
    v = torch.cat([torch.arange(-8, 8, 0.5), torch.randn(2000, generator=g) * 10, torch.tensor([4194303.5, 4194304.5])])
    a = (v * alpha).float().view(1, 1, 1, -1)
    al = torch.tensor(alpha, dtype=torch.float32)
    assert torch.equal(Q.BitAttentionQuantizer.apply(a, al), Q.bit_quant_forward_reference(a, al))
    al2 = torch.full((1,), alpha, dtype=torch.float32)
    zp = torch.full((1,), 0.25, dtype=torch.float32)
    assert torch.equal(Q._TwoBitQuant.apply(a / 3, al2, zp), Q.two_bit_quant_reference(a / 3, al2, zp))
