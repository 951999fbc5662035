"""The code the commands share (experiments/*.py are commands only; tests/test_layout.py checks it):

cli                   the command-line entry: absl flags, one error convention, SIGTERM as Ctrl-C
compile_cache         JAX's persistent compilation cache for the commands
checkpoint_eval       evaluating one checkpoint, its results.json, videos and the one reuse rule
multi_eval            evaluating every model of a multi-model workdir in one program
eval_sweep            several ways to execute one checkpoint on the same starts
pipeline              collect -> pretrain -> train -> eval -> report for one task (reproduce)
multi_study           the paper's ablations as multi-model programs (ablate)
backbone_pretraining  the sim-supervised backbone as a torchvision state dict (pretrain_backbone)
queue_lib, queue_units  the experiment queue and its lease-sized units (queue)
trace_reader          kernel totals of a JAX profiler trace (bench)
"""
