# n* by C_n = L_traj,n + L_rec,n (paper Table 5b "+ Recons.").
criterion: l2_rec
