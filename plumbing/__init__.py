"""What the repository adds around smile.py, in two layers (the direction of the imports):

    below/ ...... modules that import nothing of the project; smile.py imports them where they are there, and a copied
                  smile.py runs without them: formats (data sets read with their sizes checked first; Minari, HDF5),
                  provenance (the git commit and versions a run records), tensorboard (--tensorboard)
    record.py ... builds on smile.py (smile.py never imports it): how committed results record a run, the launcher's
                  look at a run folder, the labels of the demonstrations and the baselines' extra data checks
"""
