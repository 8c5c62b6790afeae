"""DreamSAC reference agent: controlled Hamiltonian world model (supplementary §6-§7).

Submodules: ``integrators`` (Euler / symplectic Euler / leapfrog steps for any H and g),
``hamiltonian`` (the SE(3)-invariant H_phi, the input matrix g_phi, and the
``HamiltonianDynamics`` bundle), ``encoder`` (ResNet-18 trunk, position embeddings, Slot
Attention), ``augment`` (the §6.3 kornia pipeline), ``contrastive`` (InfoNCE, Eq. 15),
``world_model`` (the SAVi posterior + Hamiltonian prior dynamics, decoder, L_vr plug),
``exploration`` (|ΔH|, running-std normalisation, annealing), ``behavior`` (tanh-Gaussian
actor, ELU critic), ``config`` (presets), ``agent`` (the registered ``dreamsac`` agent).
See agents/dreamsac/README.md.
"""
