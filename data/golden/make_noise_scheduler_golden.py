"""Golden file for wksp's noise scheduler: diffusers' DDPMScheduler and DDIMScheduler with
Diffusion Policy's settings (100 steps, squaredcos_cap_v2, epsilon, clip_sample).

    pip install torch diffusers
    python3 data/golden/make_noise_scheduler_golden.py > data/golden/noise_scheduler.json

Checked by operators/tests/noise_scheduler_golden.rs.
"""
import json

import diffusers
import torch
from diffusers import DDIMScheduler, DDPMScheduler
from diffusers.utils.torch_utils import randn_tensor

common = dict(num_train_timesteps=100, beta_schedule="squaredcos_cap_v2", clip_sample=True, prediction_type="epsilon")
gen = torch.Generator().manual_seed(0)
sample = torch.randn(2, 16, 3, generator=gen) * 1.5
eps = torch.randn(2, 16, 3, generator=gen)

out = {
    "diffusers_version": diffusers.__version__,
    "torch_version": torch.__version__,
    "sample": sample.flatten().tolist(),
    "model_output": eps.flatten().tolist(),
}
ddpm = DDPMScheduler(variance_type="fixed_small", **common)
out["alphas_cumprod"] = ddpm.alphas_cumprod.tolist()
out["add_noise_t37"] = ddpm.add_noise(sample, eps, torch.tensor([37])).flatten().tolist()

for steps in [100, 10]:
    ddpm = DDPMScheduler(variance_type="fixed_small", **common)
    ddpm.set_timesteps(steps)
    ts = ddpm.timesteps.tolist()
    out[f"ddpm_{steps}_timesteps"] = ts
    for t in [ts[0], ts[len(ts) // 2], ts[-1]]:
        # diffusers draws the step's noise with randn_tensor from the generator passed in;
        # the same seed gives the noise it used, which the Rust side is handed.
        drawn = randn_tensor(eps.shape, generator=torch.Generator().manual_seed(t), dtype=eps.dtype)
        res = ddpm.step(eps, t, sample, generator=torch.Generator().manual_seed(t))
        out[f"ddpm_{steps}_t{t}_noise"] = drawn.flatten().tolist()
        out[f"ddpm_{steps}_t{t}_prev_sample"] = res.prev_sample.flatten().tolist()
        out[f"ddpm_{steps}_t{t}_pred_original_sample"] = res.pred_original_sample.flatten().tolist()

for steps in [10, 16]:
    ddim = DDIMScheduler(set_alpha_to_one=True, **common)
    ddim.set_timesteps(steps)
    ts = ddim.timesteps.tolist()
    out[f"ddim_{steps}_timesteps"] = ts
    for t in [ts[0], ts[len(ts) // 2], ts[-1]]:
        out[f"ddim_{steps}_t{t}_prev_sample"] = ddim.step(eps, t, sample, eta=0.0).prev_sample.flatten().tolist()

print(json.dumps(out))
