"""One-question diagnostics of a trained policy or an env: where a policy leaves its expert (`expert_gap`), how
many cloud points land on a task's object (`object_points`)."""
