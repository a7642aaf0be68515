"""Optional extras of smile.py and the baselines, each imported only where its flag is handled (none of the method):

    formats ...... --dataset minari:<id> and D4RL-layout .hdf5 files, read into the .npz's arrays
    tensorboard .. --tensorboard DIR: progress.csv's scalars as TensorBoard events
"""
