# lerobot-imagine demo --config_path=configs/demo/usb_plug_in.yaml
task: USBPlugIn
seed: 0
noise: 0.0
output_dir: outputs/demo/usb_plug_in
frames: 8
image_size: 128
