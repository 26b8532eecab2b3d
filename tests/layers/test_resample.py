"""The fast grid resampling equals PyTorch's reference ops (values and gradients)."""

import pytest
import torch
import torch.nn.functional as F

from hpp.layers.resample import max_pool_to, upsample_bilinear


@pytest.mark.parametrize(
    "shape,size", [((3, 110, 16, 16), (64, 64)), ((2, 20, 8, 6), (32, 18)), ((1, 4, 5, 5), (9, 9))]
)
def test_upsample_bilinear_equals_interpolate(shape, size):
    torch.manual_seed(0)
    x = torch.randn(*shape, requires_grad=True)
    ref = F.interpolate(x, size=size, mode="bilinear", align_corners=False)
    out = upsample_bilinear(x, size)
    assert out.shape == ref.shape
    assert torch.equal(out, ref)
    # The tail's next step views the channels as (T_occ, N): the result must allow it.
    if shape[1] == 110:
        assert torch.equal(out.view(shape[0], 10, 11, *size), ref.view(shape[0], 10, 11, *size))
    grad = torch.randn_like(ref)
    (g_ref,) = torch.autograd.grad(ref, x, grad)
    (g_out,) = torch.autograd.grad(out, x, grad)
    torch.testing.assert_close(g_out, g_ref, rtol=0, atol=1e-5)


@pytest.mark.parametrize("shape,hw", [((2, 3, 5, 64, 64), (16, 16)), ((4, 32, 32), (8, 4)), ((2, 1, 30, 20), (7, 6))])
def test_max_pool_to_equals_adaptive_max_pool(shape, hw):
    torch.manual_seed(0)
    x = torch.randn(*shape)
    ref = F.adaptive_max_pool2d(x.reshape(-1, 1, *shape[-2:]), hw).view(*shape[:-2], *hw)
    assert torch.equal(max_pool_to(x, hw), ref)
    # Gradients agree where the window's max is unique (random values: everywhere).
    x.requires_grad_(True)
    grad = torch.randn(*shape[:-2], *hw)
    (g_out,) = torch.autograd.grad(max_pool_to(x, hw), x, grad)
    (g_ref,) = torch.autograd.grad(F.adaptive_max_pool2d(x.reshape(-1, 1, *shape[-2:]), hw).view_as(grad), x, grad)
    assert torch.equal(g_out, g_ref)


def test_export_keeps_the_plain_ops():
    """Under torch.export the graph holds one upsample and one pooling node (what ONNX
    runtimes implement natively), not the CPU layout tricks."""

    class Tail(torch.nn.Module):
        def forward(self, x):
            return max_pool_to(upsample_bilinear(x, (32, 32)), (8, 8))

    program = torch.export.export(Tail(), (torch.randn(2, 20, 8, 8),), strict=False)
    targets = {str(node.target) for node in program.graph.nodes if node.op == "call_function"}
    assert any("upsample_bilinear2d" in t for t in targets)
    assert any("adaptive_max_pool2d" in t for t in targets)
    assert not any("amax" in t or "transpose" in t or ".t." in t for t in targets)
