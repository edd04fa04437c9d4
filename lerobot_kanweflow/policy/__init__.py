"""The parts of `KANWeFlowPolicy` (modeling_kanweflow.py) that are not the network or the objective:

- `checkpoint`: which weights go into `model.safetensors` (the acting ones) and which into the
  checkpoint's `training_state/` (online weights, consistency target), and how they load back.
- `backends`: what computes a chunk when acting (eager/compiled PyTorch or ONNX Runtime), picked once.
- `real_time_chunking`: where the flow of a Real-Time Chunking chunk starts.
- `model_card`: the Hub model card section that names the paper and this plugin.
- `weight_averages`: the consistency target theta^- and the acting EMA, how they move after each
  optimizer step, and theta^-'s pass in training.
- `no_grad_thread`: the thread the training step's work without autograd (theta^-'s pass and
  update) runs on, beside the caller's work.
"""
