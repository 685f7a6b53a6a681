"""Motion clips (T, P) in the rig's parameter order: DeepMimic loader, resampling, tiling, path bending."""
