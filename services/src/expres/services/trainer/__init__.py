"""The trainer worker: claims adaptation jobs from the memory service's queue, runs Algorithm 1 on
stored embeddings (LoRA + THCL), gates the adapter against forgetting and publishes it."""
