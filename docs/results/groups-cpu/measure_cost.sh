for g in --group-runs --no-group-runs --group-runs --no-group-runs; do
  echo "== $g $(uptime)"
  .venv/bin/python -m experiments.compare --measure-cost --tasks=pendulum --method=sac,lfiw,remert,foda --num-seeds=1 \
    --num-envs=16 --preset=small --buffer-size=20000 --fast-size=2000 --chunk-steps=160 $g 2>&1 | grep -v "^W12\|warn"
done
