"""`expres experiment`: the paper's experiments reproduced through the running services.

Modules: `config` (presets and their episode counts, tasks, OOD pairing, methods, sweeps), `seeds` (the
seed plan: evaluation layouts never used as data), `ledger` (resumable units), `stack` (running
services, or a stack started for the run), `rollouts` (demonstrations and policy episodes through
`expres.clients.runtime`), `experiment` (the protocol, steps 0-4, and the online loop),
`retrieval_quality` (how well retrieval finds same-task neighbours), `results` / `stats` / `labels` /
`report` / `figures` (results.json -> results.md and PNGs; pure functions of the results dict), `run`
and `cli`.

The episode counts of each preset are `config.QUICK_COUNTS` and `config.FULL_COUNTS` (per task unless
said otherwise); `--source-demos`, `--demos`, `--attempts`, `--eval-in`, `--eval-ood`, `--eval-source`
and `--probes` override them.
"""
