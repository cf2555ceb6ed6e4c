# lerobot-imagine demo --config_path=configs/demo/press_button.yaml
task: PressButton
seed: 0
noise: 0.0
output_dir: outputs/demo/press_button
frames: 8
image_size: 128
