"""The memory service: experiences (SQLite + in-memory vector index), success/failure buffers,
retrieval, retrieval-augmented batches, and the job queue and adapter registry of the trainer."""
