"""`expres experiment`: the paper's experiments reproduced through the running services.

Modules: `config` (presets, tasks, OOD pairing, methods, sweeps), `seeds` (the seed plan: evaluation
layouts never used as data), `ledger` (resumable units), `stack` (running services, or a stack started
for the run), `episodes` (demonstrations and rollouts through `expres.clients.runtime`), `experiment` (the
protocol, steps 0-4), `retrieval` (retrieval quality), `results` / `stats` / `report` / `figures`
(results.json -> results.md and PNGs; pure functions of the results dict), `run` and `cli`.

Episode counts per preset (per task unless said otherwise; `--source-demos`, `--demos`, `--attempts`,
`--eval-in`, `--eval-ood`, `--eval-source`, `--probes` override them):

                                 quick   full
  source demonstrations (step 0)     2      4
  target demonstrations (total)     12     12
  base attempts (outcomes)           2      4
  eval in-distribution (target)      4     20
  eval OOD (paired domain)           2     10
  eval source (forgetting)           2      6
  retrieval probes (OOD)             1      2
  experiment seeds                   1      3  (--seeds N)

`quick` evaluates 6 models x 40 episodes; at about 1.3 s per failed 100-step episode through HTTP on
2 CPU cores (sim ~0.5 s, 25 queries x ~28 ms) that is ~5 min, plus five adaptations (the trainer's
target: <= 60 s each) and ~1 min of start-up, demonstrations and attempts: sized for <= 15 min.
"""
