"""The PyTorch twin of occjax's PointNet for ``python -m occjax.bench train``: the same network
(widths, T-Nets with identity initialisation, batch norm, dropout, feature-transform
regulariser), the same augmentation and Adam; ``copy_jax_to_torch`` copies a JAX model's
weights into it (``tests/test_bench_train.py`` checks the two compute the same function).

PyTorch is an optional extra (``make install-bench``); nothing here imports it at module level.
"""

from __future__ import annotations

import numpy as np

# The training settings both twins run with (occjax's train step is built with the same ones).
AUGMENT = dict(rotate=True, scale_min=0.9, scale_max=1.1, jitter_sigma=0.01, jitter_clip=0.05)
LEARNING_RATE = 1e-3
REGULARIZER_WEIGHT = 0.001


def torch_available() -> bool:
    try:
        import torch  # noqa: F401
    except ImportError:
        return False
    return True


def make_torch_pointnet(
    input_dim: int,
    num_classes: int,
    *,
    width: float = 1.0,
    dropout_rate: float = 0.3,
    impl: str = "linear",
):
    """The PyTorch twin of :class:`occjax.models.PointNet` (module names mirror the NNX ones).

    ``forward(points (B, N, D)) -> (logits (B, C), feature_transform (B, F, F))``; no mask (all
    points valid). Batch norm: momentum 0.1, eps 1e-5 (= the JAX model's Flax momentum 0.9).
    ``impl``: 'linear' (nn.Linear on (B*N, C)) or 'conv1d' (nn.Conv1d(k=1) on (B, C, N)).
    """
    import torch
    from torch import nn

    from occjax.models.pointnet import HEAD_FC, MLP1, MLP2, TNET_FC, TNET_MLP, scaled_width

    if impl not in ("linear", "conv1d"):
        raise ValueError(f"--torch-impl must be linear or conv1d, got {impl!r}")
    conv = impl == "conv1d"

    def w(c):
        return scaled_width(c, width)

    class SharedMLP(nn.Module):
        def __init__(self, cin, widths):
            super().__init__()
            dims = (cin, *widths)
            layer = (lambda a, b: nn.Conv1d(a, b, 1)) if conv else nn.Linear
            self.linears = nn.ModuleList(
                [layer(a, b) for a, b in zip(dims[:-1], dims[1:], strict=True)]
            )
            self.norms = nn.ModuleList([nn.BatchNorm1d(b, eps=1e-5, momentum=0.1) for b in widths])

        def forward(self, x):  # linear: (B*N, C); conv1d: (B, C, N)
            for lin, bn in zip(self.linears, self.norms, strict=True):
                x = torch.relu(bn(lin(x)))
            return x

    class FCStack(nn.Module):
        def __init__(self, cin, widths, dropout):
            super().__init__()
            dims = (cin, *widths)
            self.linears = nn.ModuleList(
                [nn.Linear(a, b) for a, b in zip(dims[:-1], dims[1:], strict=True)]
            )
            self.norms = nn.ModuleList([nn.BatchNorm1d(b, eps=1e-5, momentum=0.1) for b in widths])
            self.dropout = nn.Dropout(dropout) if dropout is not None else None

        def forward(self, x):
            for lin, bn in zip(self.linears, self.norms, strict=True):
                x = torch.relu(bn(lin(x)))
                if self.dropout is not None:
                    x = self.dropout(x)
            return x

    def pool(h, b, n):  # max over points -> (B, C)
        if conv:
            return h.amax(dim=2)
        return h.view(b, n, -1).amax(dim=1)

    def flat(x):  # (B, N, C) -> layer input layout
        b, n, c = x.shape
        return x.transpose(1, 2) if conv else x.reshape(b * n, c)

    def unflat(h, b, n):  # layer output layout -> (B, N, C)
        return h.transpose(1, 2) if conv else h.view(b, n, -1)

    class TNet(nn.Module):
        def __init__(self, k):
            super().__init__()
            self.k = k
            self.mlp = SharedMLP(k, tuple(w(c) for c in TNET_MLP))
            self.fc = FCStack(w(TNET_MLP[-1]), tuple(w(c) for c in TNET_FC), None)
            self.out = nn.Linear(w(TNET_FC[-1]), k * k)
            with torch.no_grad():
                self.out.weight.zero_()
                self.out.bias.copy_(torch.eye(k).reshape(-1))

        def forward(self, x):  # (B, N, k) -> (B, k, k)
            b, n, _ = x.shape
            g = pool(self.mlp(flat(x)), b, n)
            return self.out(self.fc(g)).view(b, self.k, self.k)

    class PointNet(nn.Module):
        def __init__(self):
            super().__init__()
            mlp1 = tuple(w(c) for c in MLP1)
            mlp2 = tuple(w(c) for c in MLP2[1:])
            head = tuple(w(c) for c in HEAD_FC)
            self.feature_dim = mlp1[-1]
            self.input_tnet = TNet(input_dim)
            self.mlp1 = SharedMLP(input_dim, mlp1)
            self.feature_tnet = TNet(self.feature_dim)
            self.mlp2 = SharedMLP(self.feature_dim, mlp2)
            self.head = FCStack(mlp2[-1], head, dropout_rate)
            self.classifier = nn.Linear(head[-1], num_classes)

        def forward(self, points):
            b, n, _ = points.shape
            x = torch.bmm(points, self.input_tnet(points))
            x = unflat(self.mlp1(flat(x)), b, n)
            transform = self.feature_tnet(x)
            x = torch.bmm(x, transform)
            g = pool(self.mlp2(flat(x)), b, n)
            return self.classifier(self.head(g)), transform

    return PointNet()


def torch_regularizer(transform, weight: float = REGULARIZER_WEIGHT):
    """``weight * mean_b ||I - A A^T||_F^2`` (torch)."""
    import torch

    eye = torch.eye(transform.shape[-1], dtype=transform.dtype)
    diff = eye - torch.bmm(transform, transform.transpose(1, 2))
    return weight * diff.square().sum(dim=(1, 2)).mean()


def torch_augment(points, gen):
    """The JAX step's augmentation (``AUGMENT``) in torch: rotation about z, scale, jitter."""
    import torch

    b = points.shape[0]
    theta = torch.rand(b, 1, generator=gen) * (2 * np.pi)
    c, s = torch.cos(theta), torch.sin(theta)
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    xyz = torch.stack([c * x - s * y, s * x + c * y, z], dim=-1)
    lo, hi = AUGMENT["scale_min"], AUGMENT["scale_max"]
    xyz = xyz * (lo + (hi - lo) * torch.rand(b, 1, 1, generator=gen))
    noise = AUGMENT["jitter_sigma"] * torch.randn(xyz.shape, generator=gen)
    xyz = xyz + noise.clamp(-AUGMENT["jitter_clip"], AUGMENT["jitter_clip"])
    return torch.cat([xyz, points[..., 3:]], dim=-1)


def copy_jax_to_torch(jax_model, torch_model) -> int:
    """Loads a :class:`occjax.models.PointNet`'s parameters and batch statistics into its
    twin from :func:`make_torch_pointnet`. Returns the number of tensors copied."""
    import torch
    from flax import nnx

    names = {
        "kernel": "weight",
        "bias": "bias",
        "scale": "weight",
        "mean": "running_mean",
        "var": "running_var",
    }
    target = dict(torch_model.named_parameters()) | dict(torch_model.named_buffers())
    copied = 0
    for path, var in nnx.to_flat_state(nnx.state(jax_model, (nnx.Param, nnx.BatchStat))):
        *mods, leaf = (str(p) for p in path)
        key = ".".join([*mods, names[leaf]])
        if key not in target:
            raise KeyError(f"JAX parameter {'/'.join(map(str, path))} has no torch twin {key!r}")
        value = np.asarray(var.get_value() if hasattr(var, "get_value") else var.value)
        dest = target[key]
        if leaf == "kernel":
            value = value.T.reshape(dest.shape)  # (in, out) -> (out, in) or (out, in, 1)
        if tuple(value.shape) != tuple(dest.shape):
            raise ValueError(f"{key}: JAX shape {value.shape} != torch shape {tuple(dest.shape)}")
        with torch.no_grad():
            dest.copy_(torch.from_numpy(np.array(value, dtype=np.float32, copy=True)))
        copied += 1
    return copied


def torch_param_count(model) -> int:
    return sum(p.numel() for p in model.parameters())


class TorchRunner:
    """The PyTorch twin's train step (Adam) and eval-mode forward on a fixed batch."""

    def __init__(self, args, pts, labels, impl: str):
        import torch

        torch.manual_seed(0)
        self.torch = torch
        self.model = make_torch_pointnet(args.input_dim, args.classes, width=args.width, impl=impl)
        self.num_params = torch_param_count(self.model)
        self.opt = torch.optim.Adam(self.model.parameters(), lr=LEARNING_RATE)
        self.points = torch.from_numpy(pts)
        self.labels = torch.from_numpy(labels.astype(np.int64))
        self.gen = torch.Generator().manual_seed(1)
        self.last_loss = float("nan")

    def train(self, steps: int) -> None:
        if steps == 0:
            return
        torch = self.torch
        self.model.train()
        for _ in range(steps):
            self.opt.zero_grad(set_to_none=True)
            logits, transform = self.model(torch_augment(self.points, self.gen))
            loss = torch.nn.functional.cross_entropy(logits, self.labels)
            loss = loss + torch_regularizer(transform)
            loss.backward()
            self.opt.step()
        self.last_loss = float(loss.detach())

    def infer(self, steps: int) -> None:
        torch = self.torch
        self.model.eval()
        with torch.inference_mode():
            for _ in range(steps):
                logits, _ = self.model(self.points)
                torch.softmax(logits, dim=-1)
