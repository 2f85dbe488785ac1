# The paper's stability-aware criterion C_n = L_traj,n + L_rec,n + 0.1 S_n picks n*, the score head's target.
criterion: l2_rec_stability
