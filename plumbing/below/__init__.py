"""Below smile.py: modules that import no module of the project, which smile.py imports when they are there (a
copied smile.py runs without them and says what it gives up):

    formats ...... data sets read with their headers checked first: .npz, Minari ids, D4RL-layout .hdf5 files
    provenance ... what a run records of its code: the git commit, the library versions
    tensorboard .. --tensorboard DIR: progress.csv's scalars as TensorBoard events
"""
