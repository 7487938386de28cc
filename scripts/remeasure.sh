#!/usr/bin/env bash
# Re-measure every published number for the shipped model (and the ablations, when exported):
# the synth-v1 evaluation reports (one pass, 1-4 render-and-refine passes, and 1-3 passes with
# the classical polish), the polish settings, the pipeline benchmark (passes and polish rows
# included), the three sweeps (Fig. 5, 6a, 6b), the qualitative figure, the service benchmark,
# and the docs/results.md tables they fill.
#
#   scripts/remeasure.sh [MODEL_DIR] [ABLATIONS_DIR]
#
# MODEL_DIR defaults to models/gmflow-small, ABLATIONS_DIR to models/ablations: the fine-tune
# control (A0', the full model given the same extra steps as the ablations) in
# gmflow-small-control, B0 in gmflow-small-nogmc, C0 in gmflow-small-noshape; their graphs are exported
# from the stored float16 checkpoints when missing (models/ablations/README.md); a missing one is
# reported as not trained.
# Needs the dev venv (make venv-dev) and data/synth-v1; the sweep sets under data/sweeps/ are
# generated on first use.  About 40 minutes on two cores with cached classical results; run it
# with nothing else on the CPU, since the benchmarks time this machine.
set -euo pipefail

MODEL=${1:-models/gmflow-small}
ABLATIONS=${2:-models/ablations}
# the head readout's reports (superseded as the default's readout, cited by docs/accuracy.md)
ARCHIVE=${ARCHIVE:-docs/results/archive/$(basename "$MODEL")}
PY=${PY:-.venv/bin/python}
EXTRA=(--extra-model "A0 +5k fine-tune (control)=$ABLATIONS/gmflow-small-control"
       --extra-model "B0 no GMC (+5k fine-tune)=$ABLATIONS/gmflow-small-nogmc"
       --extra-model "C0 no shape constraint (+5k fine-tune)=$ABLATIONS/gmflow-small-noshape")

set -x
for ablation in "$ABLATIONS"/gmflow-small-control "$ABLATIONS"/gmflow-small-nogmc "$ABLATIONS"/gmflow-small-noshape; do
    if [ -f "$ablation/checkpoint.pt" ] && [ ! -f "$ablation/manifest.json" ]; then
        "$PY" -m model_export.export --checkpoint "$ablation/checkpoint.pt" --out "$ablation"
    fi
done
# the manifest's readout (eval-synth-v1, eval-synth-v1-passes3, beside the model) and the head's, under
# the names docs/accuracy.md cites in $ARCHIVE: the passes and polish tables are the head readout's
"$PY" -m model_export.evaluate --model "$MODEL" --data data/synth-v1 --threads 2
"$PY" -m model_export.evaluate --model "$MODEL" --data data/synth-v1 --threads 2 --passes 3
"$PY" -m model_export.evaluate --model "$MODEL" --data data/synth-v1 --threads 2 --passes 3 --polish 2 \
    --out "$MODEL/eval-synth-v1-passes3-polish2-aligned-readout"
"$PY" -m model_export.evaluate --model "$MODEL" --data data/synth-v1 --threads 2 --pose-readout head \
    --out "$ARCHIVE/eval-synth-v1-head-readout"
"$PY" -m model_export.evaluate --model "$MODEL" --data data/synth-v1 --threads 2 --passes 4 --pose-readout head \
    --out "$ARCHIVE/eval-synth-v1-passes4"
for passes in 1 2 3; do
    name=$([ "$passes" -gt 1 ] && echo "passes$passes-")polish2
    "$PY" -m model_export.evaluate --model "$MODEL" --data data/synth-v1 --threads 2 --passes "$passes" --polish 2 \
        --pose-readout head --out "$ARCHIVE/eval-synth-v1-$name"
done
"$PY" -m research.probes.polish_variants --model "$MODEL" --passes 1 --variants '[{}, {"dis_preset": 1}]' \
    > docs/results/probes/polish_variants_pass1.txt
"$PY" -m research.probes.polish_variants --model "$MODEL" --passes 3 --max-visib 0.7 --variants '[{}, {"min_alignment": 0.3}]' \
    > docs/results/probes/polish_variants_pass3_occluded.txt
"$PY" -m research.probes.polish_variants --model "$MODEL" --passes 3 --max-visib 0.4 \
    --variants '[{}, {"min_alignment": -1.0, "alignment_tolerance": 2.0}]' \
    > docs/results/probes/polish_variants_pass3_below04_unguarded.txt
# the Performance tables are the head readout's; --readouts adds what the aligned one costs
"$PY" -m service.cli bench pipeline --model "$MODEL" --threads 2 --polish 1 2 --pose-readout head \
    --readouts head flow_pnp_visible_aligned --json docs/results/bench/bench_pipeline.json > docs/results/bench/bench_pipeline.txt
# the sweeps read every model out with the pose head (the ablations ship the head's readout,
# so the paper's ablations compare like for like; docs/results.md)
"$PY" -m model_export.sweeps --model "$MODEL" --pose-readout head --sweeps iterations --methods gmflow,classical,init "${EXTRA[@]}" \
    --classical-samples 270 --out docs/results/paper --bench-json docs/results/bench/bench_pipeline.json
"$PY" -m model_export.sweeps --model "$MODEL" --pose-readout head --sweeps occlusion,noise --methods gmflow,classical,init "${EXTRA[@]}" \
    --samples-per-point 50 --classical-samples 270 --out docs/results/paper --bench-json docs/results/bench/bench_pipeline.json
"$PY" -m model_export.figures --model "$MODEL" --out docs/results/paper/qualitative.png
"$PY" -m service.cli bench service --pose-readout head --json docs/results/bench/bench_service.json \
    > docs/results/bench/bench_service.txt
