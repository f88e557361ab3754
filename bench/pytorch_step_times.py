"""PyTorch CPU timings of the same models and steps `wksp bench` times in candle.

    pip install torch lerobot diffusers scipy
    python3 bench/pytorch_step_times.py SPEC.json      (`wksp bench` writes SPEC and calls this)

SPEC is a list of cases written by `wksp bench` (src/bench.rs), so both sides time one
definition of the sizes:
  encoder       one workspace-encoder training step: encoder + set decoder forward, Hungarian-
                matched set loss (scipy), backward, clip, AdamW
  policy-train  one diffusion-policy training step: LeRobot's DiffusionConditionalUnet1d,
                DDPM noise (diffusers, squaredcos_cap_v2), MSE, backward, AdamW
  replan        one policy replan: DDIM with `inference_steps` U-Net calls (diffusers)
The encoder is written here from the paper's description, layer for layer as wksp builds it
(pre-norm blocks, GELU MLPs, per-step tokens [obs, proprio, slot] with learned within-step and
sinusoidal step embeddings, causal mask; DETR decoder with cross-attention to one token).
Prints {case name: milliseconds per step} as JSON (the median of `repeats` after `warmup`).
"""
import json
import math
import statistics
import sys
import time
from types import SimpleNamespace

import torch
import torch.nn as nn
import torch.nn.functional as F
from scipy.optimize import linear_sum_assignment


def timed(fn, warmup, repeats):
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * statistics.median(times)


class Mlp(nn.Module):
    def __init__(self, i, h, o):
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(i, h), nn.Linear(h, o)

    def forward(self, x):
        return self.fc2(F.gelu(self.fc1(x)))


class Block(nn.Module):
    def __init__(self, d, heads, ratio):
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.attn = nn.MultiheadAttention(d, heads, batch_first=True)
        self.mlp = Mlp(d, round(d * ratio), d)

    def forward(self, x, mask):
        h = self.ln1(x)
        x = x + self.attn(h, h, h, attn_mask=mask, need_weights=False)[0]
        return x + self.mlp(self.ln2(x))


class DecoderLayer(nn.Module):
    def __init__(self, d, heads, ratio):
        super().__init__()
        self.ln1, self.ln2 = nn.LayerNorm(d), nn.LayerNorm(d)
        self.self_attn = nn.MultiheadAttention(d, heads, batch_first=True)
        self.cross_v, self.cross_o = nn.Linear(d, d), nn.Linear(d, d)
        self.mlp = Mlp(d, round(d * ratio), d)

    def forward(self, q, memory):
        h = self.ln1(q)
        q = q + self.self_attn(h, h, h, need_weights=False)[0]
        q = q + self.cross_o(self.cross_v(memory))
        return q + self.mlp(self.ln2(q))


def sinusoid(n, d):
    pos = torch.arange(n, dtype=torch.float64)[:, None]
    i = torch.arange(d)
    freq = 10000.0 ** (-(i // 2 * 2).double() / d)
    angle = pos * freq
    return torch.where(i % 2 == 0, angle.sin(), angle.cos()).float()


class WorkspaceModel(nn.Module):
    def __init__(self, c):
        super().__init__()
        d = c["hidden"]
        self.patches = c.get("patches")
        if self.patches:
            self.obs_proj = nn.Linear(c["obs_dim"], d)
            self.query = nn.Parameter(torch.randn(1, 1, d) * 0.02)
            self.pooler = nn.MultiheadAttention(d, c["pooler_heads"], batch_first=True)
        else:
            self.obs_proj = nn.Linear(c["obs_dim"], d)
        self.proprio = Mlp(c["proprio_dim"], d, d)
        self.within = nn.Parameter(torch.randn(3, d) * 0.02)
        self.blocks = nn.ModuleList([Block(d, c["heads"], c["mlp_ratio"]) for _ in range(c["layers"])])
        self.ln_f = nn.LayerNorm(d)
        self.queries = nn.Parameter(torch.randn(c["slots"], d))
        self.dec = nn.ModuleList([DecoderLayer(d, c["decoder_heads"], c["mlp_ratio"]) for _ in range(c["decoder_layers"])])
        self.ln = nn.LayerNorm(d)
        widths = [d] + [c["trunk_hidden"]] * c["trunk_layers"]
        self.trunk = nn.ModuleList([nn.Linear(a, b) for a, b in zip(widths, widths[1:])])
        self.feature, self.existence = nn.Linear(widths[-1], c["feature_dim"]), nn.Linear(widths[-1], 1)
        self.d = d

    def forward(self, obs, proprio, z):
        b, t = z.shape[:2]
        if self.patches:
            kv = self.obs_proj(obs.reshape(b * t, *obs.shape[2:]))
            o = self.pooler(self.query.expand(b * t, 1, self.d), kv, kv, need_weights=False)[0].reshape(b, t, self.d)
        else:
            o = self.obs_proj(obs)
        x = torch.stack([o, self.proprio(proprio), z], 2) + self.within + sinusoid(t, self.d)[:, None, :]
        x = x.reshape(b, 3 * t, self.d)
        mask = torch.triu(torch.full((3 * t, 3 * t), float("-inf")), 1)
        for blk in self.blocks:
            x = blk(x, mask)
        w = self.ln_f(x.reshape(b, t, 3, self.d)[:, :, 2]).reshape(b * t, self.d)
        q = self.queries.expand(b * t, -1, -1)
        memory = w[:, None, :]
        for layer in self.dec:
            q = layer(q, memory)
        h = self.ln(q)
        for lin in self.trunk:
            h = F.gelu(lin(h))
        return self.feature(h), self.existence(h).squeeze(-1)


def set_loss(features, logits, targets):
    # targets: [N, k, F], every set of size k (as wksp bench builds them)
    n, m, _ = features.shape
    k = targets.shape[1]
    with torch.no_grad():
        cost = 0.5 * torch.cdist(targets, features) ** 2 + F.softplus(-logits)[:, None, :]
    rows, cols = [], []
    for i in range(n):
        r, c = linear_sum_assignment(cost[i].numpy())
        rows.append(r)
        cols.append(c)
    idx = torch.arange(n)[:, None]
    cols = torch.as_tensor(cols)
    matched = features[idx, cols]
    l_feat = ((matched - targets) ** 2).sum(-1).mean()
    exists = torch.zeros(n, m)
    exists[idx, cols] = 1.0
    return l_feat + F.binary_cross_entropy_with_logits(logits, exists)


def encoder_case(c):
    torch.manual_seed(0)
    model = WorkspaceModel(c)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    b, t = c["batch"], c["steps_per_episode"]
    obs = torch.randn(b, t, c["patches"], c["obs_dim"]) if c.get("patches") else torch.randn(b, t, c["obs_dim"])
    proprio, z = torch.randn(b, t, c["proprio_dim"]), torch.randn(b, t, c["hidden"])
    targets = torch.randn(b * t, c["set_size"], c["feature_dim"])

    def step():
        opt.zero_grad()
        f, l = model(obs, proprio, z)
        set_loss(f, l, targets).backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()

    return step


def unet(c):
    from lerobot.policies.diffusion.modeling_diffusion import DiffusionConditionalUnet1d

    config = SimpleNamespace(
        diffusion_step_embed_dim=c["step_embed_dim"],
        action_feature=SimpleNamespace(shape=(c["action_dim"],)),
        down_dims=tuple(c["down_dims"]),
        kernel_size=c["kernel_size"],
        n_groups=c["n_groups"],
        use_film_scale_modulation=True,
    )
    return DiffusionConditionalUnet1d(config, global_cond_dim=c["cond_dim"])


def policy_case(c):
    from diffusers import DDPMScheduler

    torch.manual_seed(0)
    net = unet(c)
    sched = DDPMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True, prediction_type="epsilon")
    opt = torch.optim.AdamW(net.parameters(), lr=1e-4)
    b = c["batch"]
    actions, cond = torch.randn(b, c["horizon"], c["action_dim"]), torch.randn(b, c["cond_dim"])

    def step():
        opt.zero_grad()
        noise = torch.randn_like(actions)
        k = torch.randint(0, 100, (b,))
        pred = net(sched.add_noise(actions, noise, k), k, global_cond=cond)
        F.mse_loss(pred, noise).backward()
        torch.nn.utils.clip_grad_norm_(net.parameters(), 1.0)
        opt.step()

    return step


def replan_case(c):
    from diffusers import DDIMScheduler

    torch.manual_seed(0)
    net = unet(c).eval()
    sched = DDIMScheduler(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True, prediction_type="epsilon")
    sched.set_timesteps(c["inference_steps"])
    b = c["batch"]
    cond = torch.randn(b, c["cond_dim"])

    @torch.no_grad()
    def step():
        x = torch.randn(b, c["horizon"], c["action_dim"])
        for k in sched.timesteps:
            x = sched.step(net(x, k.expand(b), global_cond=cond), k, x).prev_sample

    return step


def main():
    spec = json.load(open(sys.argv[1]))
    torch.set_num_threads(spec["threads"])
    out = {"torch": torch.__version__, "threads": torch.get_num_threads(), "ms": {}}
    for case in spec["cases"]:
        make = {"encoder": encoder_case, "policy-train": policy_case, "replan": replan_case}[case["kind"]]
        out["ms"][case["name"]] = timed(make(case), case["warmup"], case["repeats"])
    print(json.dumps(out))


if __name__ == "__main__":
    main()
