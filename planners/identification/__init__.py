"""Dynamic parameter identification (paper Sect. 2.1).

Base parameters by QR with column pivoting (eq. 1), an optimized Fourier excitation (eqs. 4-9),
measurement on the PyBullet plant, weighted least squares (eqs. 2, 3, 10) and verification on a
second trajectory (Fig. 2). ``pipeline.identify`` runs it all; ``waiter identify`` is its CLI.
"""
