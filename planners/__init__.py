"""planners: deciding motion - identification, the time-optimal OCP, TOPP-RA, policies, RL."""
