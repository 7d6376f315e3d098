# tpsdrive demo --config configs/camera_prompt.yaml --out runs/camera_prompt
#
# The demo with the paper's image input: the six cameras enter the VLM's prompt (Qwen3.5-VL's ViT on each
# 256 x 144 image, its patch merger into the LM), the ViT blocks under LoRA and the projector trained in full, as
# configs/paper.yaml trains them. Everything else is configs/demo.yaml (the raster BEV's tokens beside the images),
# so the two reports compare the prompt without and with the cameras on the same world and budgets (README,
# "The cameras in the prompt").
base: demo.yaml
stage2:
  model:
    prompt:
      cameras: [CAM_FRONT, CAM_FRONT_RIGHT, CAM_FRONT_LEFT, CAM_BACK, CAM_BACK_LEFT, CAM_BACK_RIGHT]
    vlm:
      vision_encoder: lora      # the ViT blocks adapted (patch embedding frozen)
      projector: full           # the vision -> LM merger trained
