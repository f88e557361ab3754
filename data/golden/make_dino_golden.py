"""Golden files for the DINOv2 and DINOv3 backbones (operators/src/vision/dinov{2,3}.rs,
dinov3_convnext.rs):
tiny randomly initialised Hugging Face `transformers` models with their image processors,
saved the way `save_pretrained` saves them, a test frame, and the processor's pixel values and
the model's last hidden state for it; plus the processor's pixel values for a frame it must
resize (`resized`), which our float resampling approximates.

    pip install torch transformers==5.27.1 pillow torchvision
    python3 data/golden/make_dino_golden.py [NAME ...]

Writes data/golden/dinov2-tiny/, data/golden/dinov3-tiny/ and data/golden/dinov3-convnext-tiny/
(or only the NAMEs given): config.json, model.safetensors, preprocessor_config.json, frame.png,
resized.png, golden.json. The first two were made with torch 2.15.0, the third with 2.10.0
(each golden.json records its versions; random initialization differs between them).

DINOv2: the frame is 24 x 28 so that the center crop (to 24 x 24) is exercised, and the
position grid (4 x 4 at image_size 16) is interpolated to the 6 x 6 patch grid of the crop.
DINOv3: 2 register tokens, RoPE on a 6 x 6 grid (image_size 16: the RoPE needs no grid), the
frame already 24 x 24.
DINOv3 ConvNeXt: four stages (a 4 x 4 stem, then 2 x 2 downsampling: stride 32), depths 1, 2,
1, 1, on a 96 x 96 frame: a 3 x 3 grid of 32-wide tokens after the pooled token.
"""

import json
import os
import sys

import numpy as np
import torch
from PIL import Image
from transformers import (
    AutoImageProcessor,
    BitImageProcessor,
    DINOv3ConvNextConfig,
    DINOv3ConvNextModel,
    DINOv3ViTConfig,
    DINOv3ViTImageProcessor,
    DINOv3ViTModel,
    Dinov2Config,
    Dinov2Model,
)

HERE = os.path.dirname(os.path.abspath(__file__))


def frame(width, height):
    rng = np.random.default_rng(7)
    pixels = rng.integers(0, 256, size=(height, width, 3), dtype=np.uint8)
    return Image.fromarray(pixels, "RGB")


def save(name, model, processor, size, resized_size):
    out = os.path.join(HERE, name)
    os.makedirs(out, exist_ok=True)
    with torch.no_grad():
        for p in model.parameters():
            p.normal_(0.0, 0.2)
    model.save_pretrained(out, safe_serialization=True)
    processor.save_pretrained(out)
    # Read the processor back as a user would, so the golden is what the saved files produce.
    processor = AutoImageProcessor.from_pretrained(out)
    image = frame(*size)
    image.save(os.path.join(out, "frame.png"))
    resized = frame(*resized_size)
    resized.save(os.path.join(out, "resized.png"))
    pixels = processor(images=image, return_tensors="pt")["pixel_values"]
    resized_pixels = processor(images=resized, return_tensors="pt")["pixel_values"]
    with torch.no_grad():
        hidden = model(pixel_values=pixels).last_hidden_state
    golden = {
        "transformers": __import__("transformers").__version__,
        "torch": torch.__version__,
        "pixel_values_shape": list(pixels.shape),
        "pixel_values": pixels.flatten().tolist(),
        "last_hidden_state_shape": list(hidden.shape),
        "last_hidden_state": hidden.flatten().tolist(),
        "processor": type(processor).__name__,
        "resized_pixel_values_shape": list(resized_pixels.shape),
        "resized_pixel_values": resized_pixels.flatten().tolist(),
    }
    with open(os.path.join(out, "golden.json"), "w") as f:
        json.dump(golden, f)


def main(names):
    mean, std = [0.485, 0.456, 0.406], [0.229, 0.224, 0.225]
    if "dinov2-tiny" in names:
        torch.manual_seed(0)
        v2 = Dinov2Config(hidden_size=32, num_hidden_layers=2, num_attention_heads=4, mlp_ratio=2, patch_size=4, image_size=16, layerscale_value=0.5)
        v2_processor = BitImageProcessor(size={"shortest_edge": 24}, crop_size={"height": 24, "width": 24}, do_center_crop=True, image_mean=mean, image_std=std)
        save("dinov2-tiny", Dinov2Model(v2).eval(), v2_processor, (28, 24), (40, 30))
    if "dinov3-tiny" in names:
        torch.manual_seed(1)
        v3 = DINOv3ViTConfig(hidden_size=32, intermediate_size=64, num_hidden_layers=2, num_attention_heads=4, patch_size=4, image_size=16, num_register_tokens=2, layerscale_value=0.5)
        v3_processor = DINOv3ViTImageProcessor(size={"height": 24, "width": 24}, image_mean=mean, image_std=std)
        save("dinov3-tiny", DINOv3ViTModel(v3).eval(), v3_processor, (24, 24), (40, 30))
    if "dinov3-convnext-tiny" in names:
        torch.manual_seed(2)
        cn = DINOv3ConvNextConfig(hidden_sizes=[8, 16, 24, 32], depths=[1, 2, 1, 1], image_size=96, layer_scale_init_value=0.5)
        cn_processor = DINOv3ViTImageProcessor(size={"height": 96, "width": 96}, image_mean=mean, image_std=std)
        save("dinov3-convnext-tiny", DINOv3ConvNextModel(cn).eval(), cn_processor, (96, 96), (40, 30))


if __name__ == "__main__":
    main(sys.argv[1:] or ["dinov2-tiny", "dinov3-tiny", "dinov3-convnext-tiny"])
