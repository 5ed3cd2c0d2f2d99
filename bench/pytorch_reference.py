"""PyTorch reference of one MetaView meta-training task, for the side-by-side throughput benchmark.

The same model and task as `metaview-train bench` (deployable variant): 5-way 1-shot, 5 queries
per class, T = 3 glimpses, all 30 objects of a task batched per glimpse; Conv4 (32 filters,
BatchNorm in training mode), move embedding 64, fusion 256, GRU cell 256, policy over 25 moves
with no-revisit masking, prototype head plus one closed-form gradient step with a learned step
size, loss = CE + 10 * REINFORCE (leave-one-out baseline) - 0.003 * entropy, Adam.

Views come from a MetaView view-grid dataset file (safetensors). Run by bench/throughput.sh,
which installs torch from the package registry; not part of CI.

    python3 bench/pytorch_reference.py DATASET SPLIT_JSON [--tasks 20] [--threads 2]
"""

import argparse
import json
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
from safetensors import safe_open


class Net(nn.Module):
    def __init__(self, moves=25, filters=32, hidden=256, embed=64, fusion=256, size=32):
        super().__init__()
        layers = []
        for i in range(4):
            layers += [nn.Conv2d(1 if i == 0 else filters, filters, 3, padding=1), nn.BatchNorm2d(filters), nn.ReLU(), nn.MaxPool2d(2)]
        self.encoder = nn.Sequential(*layers)
        features = filters * (size // 16) ** 2
        self.move_embedding = nn.Linear(moves, embed)
        self.fusion = nn.Linear(features + embed, fusion)
        self.gru = nn.GRUCell(fusion, hidden)
        self.policy = nn.Linear(hidden, moves)
        self.step_size = nn.Parameter(torch.tensor([0.1]))
        self.hidden = hidden
        self.moves = moves


def grid_moves(elevations=5, azimuths=6, radius=2):
    return [(de, da) for de in range(-radius, radius + 1) for da in range(-radius, radius + 1)]


def task_loss(net, views, objects, starts, labels_s, labels_q, rng, way=5, glimpses=3):
    moves = grid_moves()
    n = len(objects)
    e_count, a_count = views.shape[1], views.shape[2]
    poses = list(starts)
    seen = [{p} for p in poses]
    h = torch.zeros(n, net.hidden)
    prev = torch.zeros(n, net.moves)
    prev[:, moves.index((0, 0))] = 1.0
    log_prob = torch.zeros(n)
    entropy = torch.zeros(n)
    for t in range(glimpses):
        x = torch.from_numpy(np.stack([views[o, e, a] for o, (e, a) in zip(objects, poses)])).float().div_(255.0).unsqueeze(1)
        f = net.encoder(x).flatten(1)
        z = F.relu(net.fusion(torch.cat([f, net.move_embedding(prev)], 1)))
        h = net.gru(z, h)
        if t + 1 == glimpses:
            break
        logits = net.policy(h)
        mask = torch.zeros(n, net.moves)
        targets = [[(min(max(e + de, 0), e_count - 1), (a + da) % a_count) for de, da in moves] for e, a in poses]
        for i in range(n):
            visited = [tg in seen[i] for tg in targets[i]]
            if not all(visited):
                mask[i, torch.tensor(visited)] = -1e9
        log_p = F.log_softmax(logits + mask, -1)
        p = log_p.exp()
        entropy = entropy - (p * log_p.clamp(min=-1e4)).sum(-1)
        chosen = torch.multinomial(p.detach(), 1, generator=rng).squeeze(1)
        log_prob = log_prob + log_p.gather(1, chosen.unsqueeze(1)).squeeze(1)
        prev = F.one_hot(chosen, net.moves).float()
        poses = [targets[i][c] for i, c in enumerate(chosen.tolist())]
        for i in range(n):
            seen[i].add(poses[i])
    entropy = entropy / (glimpses - 1)
    ns = len(labels_s)
    support, query = h[:ns], h[ns:]
    ys = torch.tensor(labels_s)
    yq = torch.tensor(labels_q)
    onehot = F.one_hot(ys, way).float()
    means = (onehot / onehot.sum(0)).t() @ support
    w, b = 2 * means, -(means ** 2).sum(1)
    g = (F.softmax(support @ w.t() + b, -1) - onehot) / ns
    w = w - net.step_size * (g.t() @ support)
    b = b - net.step_size * g.sum(0)
    logits_q = query @ w.t() + b
    ce = F.cross_entropy(logits_q, yq)
    reward = (logits_q.argmax(-1) == yq).float()
    advantage = reward - (reward.sum() - reward) / (len(reward) - 1)
    reinforce = -(advantage * log_prob[ns:]).mean()
    return ce + 10.0 * reinforce - 0.003 * entropy[ns:].mean()


def main():
    parser = argparse.ArgumentParser()
    parser.add_argument("dataset")
    parser.add_argument("split")
    parser.add_argument("--tasks", type=int, default=20)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--channels-last", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    with safe_open(args.dataset, "np") as f:
        views = f.get_tensor("views")
        labels = f.get_tensor("labels")
        classes = json.loads(f.metadata()["classes"])
    train = [classes.index(c) for c in json.load(open(args.split))["meta_train"]]
    by_class = {c: np.flatnonzero(labels == c) for c in train}
    pool = [c for c in train if len(by_class[c]) >= 6]
    rng = np.random.default_rng(0)
    torch_rng = torch.Generator().manual_seed(0)
    net = Net()
    if args.channels_last:
        net = net.to(memory_format=torch.channels_last)
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    e_count, a_count = views.shape[1], views.shape[2]
    forward = backward = step = 0.0
    for i in range(args.tasks + 2):
        picked = rng.choice(pool, 5, replace=False)
        support, query, ls, lq = [], [], [], []
        for label, c in enumerate(picked):
            objs = rng.choice(by_class[c], 6, replace=False)
            support.append(objs[0]); ls.append(label)
            query.extend(objs[1:]); lq.extend([label] * 5)
        objects = support + query
        starts = [(int(rng.integers(e_count)), int(rng.integers(a_count))) for _ in objects]
        t0 = time.perf_counter()
        loss = task_loss(net, views, objects, starts, ls, lq, torch_rng)
        t1 = time.perf_counter()
        opt.zero_grad()
        loss.backward()
        t2 = time.perf_counter()
        opt.step()
        t3 = time.perf_counter()
        if i >= 2:
            forward += t1 - t0
            backward += t2 - t1
            step += t3 - t2
    n = args.tasks
    print(
        f"pytorch {torch.__version__} threads {args.threads}{' channels_last' if args.channels_last else ''}: "
        f"forward {1e3 * forward / n:.1f} ms, backward {1e3 * backward / n:.1f} ms, optimizer {1e3 * step / n:.1f} ms per task; "
        f"{n / (forward + backward + step):.2f} tasks/s"
    )


if __name__ == "__main__":
    main()
