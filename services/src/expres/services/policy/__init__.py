"""The embedded Vision-Language-Action policy: frozen fused encoder, LoRA-ready trunk, binned action chunks.

The model code: it imports neither the simulator nor any service (docs/architecture.md). The seams are
`expres.services.policy.protocol` (what the services and the trainer are typed on); the embedded implementation
is `expres.services.policy.embedded` (`load_policy`, `EmbeddedPolicy`). The package itself imports nothing, so
importing a light module (`config`, `protocol`) does not import torch.
"""
