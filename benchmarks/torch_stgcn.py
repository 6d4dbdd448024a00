"""The PyTorch speed peer of ST-GCN++ (the same network as jaxgest.models.st_gcn, PYSKL's structure), one JSON line.

    python benchmarks/torch_stgcn.py --batch 64 --steps 10            # eager
    python benchmarks/torch_stgcn.py --batch 64 --steps 10 --compile  # torch.compile of forward + loss

Shapes: NTU-60 joints, 2 persons x 25 joints x 3, T = 100 frames (PYSKL's clip length), 60 classes;
SGD momentum 0.9 Nesterov, weight decay 5e-4, cross-entropy. Needs torch (``pip install torch==2.13.0``,
the CPU build); not part of the library. Prints {"impl", "model", "batch", "steps", "samples_per_s", "step_ms",
"cpu_ms", "minor_faults_per_step", ...} (process CPU time and page faults per step, as benchmarks.train_step's);
``--device cuda`` and ``--dtype bfloat16`` as in benchmarks/torch_reference.py.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
import torch.nn as nn

sys.path.insert(
    0, str(Path(__file__).resolve().parents[1])
)  # the adjacency comes from jaxgest.skeleton.graphs (numpy only)
from benchmarks.torch_reference import add_peer_args, on_device, peer_step, record, time_steps  # noqa: E402
from jaxgest.skeleton import graphs  # noqa: E402

FRAMES, PERSONS, JOINTS, COORDS, CLASSES = 100, 2, 25, 3, 60
BLOCKS = ((64, 1), (64, 1), (64, 1), (64, 1), (128, 2), (128, 1), (128, 1), (256, 2), (256, 1), (256, 1))


class TemporalConv(nn.Sequential):
    def __init__(self, cin, cout, kernel=1, stride=1, dilation=1, bn=True):
        pad = (kernel + (kernel - 1) * (dilation - 1) - 1) // 2
        layers = [nn.Conv2d(cin, cout, (kernel, 1), (stride, 1), (pad, 0), (dilation, 1))]
        super().__init__(*layers, *([nn.BatchNorm2d(cout)] if bn else []))


class GraphConv(nn.Module):
    def __init__(self, cin, cout, a):
        super().__init__()
        self.a = nn.Parameter(a.clone())
        self.conv = nn.Conv2d(cin, cout * a.shape[0], 1)
        self.down = TemporalConv(cin, cout) if cin != cout else nn.Identity()
        self.bn, self.k = nn.BatchNorm2d(cout), a.shape[0]

    def forward(self, x):
        n, _, t, v = x.shape
        y = self.conv(x).view(n, self.k, -1, t, v)
        return torch.relu(self.bn(torch.einsum("nkctv,kvw->nctw", y, self.a)) + self.down(x))


class MultiScaleTCN(nn.Module):
    def __init__(self, cin, cout, stride):
        super().__init__()
        mid = cout // 6
        branches = []
        for i, cfg in enumerate([(3, 1), (3, 2), (3, 3), (3, 4), "max", "1x1"]):
            c = cout - 5 * mid if i == 0 else mid
            if cfg == "1x1":
                branches.append(nn.Conv2d(cin, c, 1, (stride, 1)))
            elif cfg == "max":
                branches.append(
                    nn.Sequential(
                        nn.Conv2d(cin, c, 1), nn.BatchNorm2d(c), nn.ReLU(), nn.MaxPool2d((3, 1), (stride, 1), (1, 0))
                    )
                )
            else:
                branches.append(
                    nn.Sequential(
                        nn.Conv2d(cin, c, 1),
                        nn.BatchNorm2d(c),
                        nn.ReLU(),
                        TemporalConv(c, c, cfg[0], stride, cfg[1], bn=False),
                    )
                )
        self.branches = nn.ModuleList(branches)
        self.transform = nn.Sequential(nn.BatchNorm2d(cout), nn.ReLU(), nn.Conv2d(cout, cout, 1))
        self.bn = nn.BatchNorm2d(cout)

    def forward(self, x):
        return self.bn(self.transform(torch.cat([b(x) for b in self.branches], 1)))


class Block(nn.Module):
    def __init__(self, cin, cout, stride, a, residual=True):
        super().__init__()
        self.gcn, self.tcn = GraphConv(cin, cout, a), MultiScaleTCN(cout, cout, stride)
        if not residual:
            self.res = None
        elif cin == cout and stride == 1:
            self.res = nn.Identity()
        else:
            self.res = TemporalConv(cin, cout, 1, stride)

    def forward(self, x):
        y = self.tcn(self.gcn(x))
        return torch.relu(y if self.res is None else y + self.res(x))


class STGCN(nn.Module):
    def __init__(self):
        super().__init__()
        a = torch.tensor(graphs.spatial_adjacency(graphs.layout_graph("NTU25")))
        self.data_bn = nn.BatchNorm1d(COORDS * JOINTS)
        blocks, cin = [], COORDS
        for i, (cout, stride) in enumerate(BLOCKS):
            blocks.append(Block(cin, cout, stride, a, residual=i > 0))
            cin = cout
        self.blocks = nn.Sequential(*blocks)
        self.head = nn.Linear(cin, CLASSES)

    def forward(self, x):  # (N, M, T, V, C)
        n, m, t, v, c = x.shape
        x = self.data_bn(x.permute(0, 1, 3, 4, 2).reshape(n * m, v * c, t))
        x = x.view(n, m, v, c, t).permute(0, 1, 3, 4, 2).reshape(n * m, c, t, v)
        x = self.blocks(x)
        return self.head(x.mean((2, 3)).view(n, m, -1).mean(1))


def make_step(batch: int, compile_loss: bool, device: str = "cpu", dtype: str = "float32"):
    model = STGCN().to(device)
    opt = torch.optim.SGD(model.parameters(), lr=0.1, momentum=0.9, nesterov=True, weight_decay=5e-4)
    x = torch.randn(batch, PERSONS, FRAMES, JOINTS, COORDS, device=device)
    y = torch.randint(0, CLASSES, (batch,), device=device)
    loss = lambda: nn.functional.cross_entropy(model(x), y)  # noqa: E731
    return peer_step(model, opt, loss, compile_loss, device, dtype), sum(p.numel() for p in model.parameters())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", choices=["stgcn"], default="stgcn")
    add_peer_args(ap)
    args = ap.parse_args()
    on_device(args.device)
    step, params = make_step(args.batch, args.compile, args.device, args.dtype)
    print(json.dumps(record(args, time_steps(step, args.steps, args.warmup, args.device), params=params)))


if __name__ == "__main__":
    main()
