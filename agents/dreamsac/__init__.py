"""DreamSAC reference agent: controlled Hamiltonian world model (supplementary §6-§7).

Submodules: ``integrators`` (Euler / symplectic Euler / leapfrog steps for any H and g),
``hamiltonian`` (the SE(3)-invariant H_phi, the input matrix g_phi, and the
``HamiltonianDynamics`` bundle used by the world model).
"""
