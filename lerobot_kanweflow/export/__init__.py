"""Deployment of the act path outside eager PyTorch: ONNX export (`kanweflow-export`) and the ONNX Runtime
backend that `--policy.inference.backend=onnxruntime` selects. Needs the `export` extra
(`onnx`, `onnxscript`, `onnxruntime`); nothing here is imported by the policy unless that backend is chosen.
"""
