"""Evaluation: keyframe metrics (MSE/PSNR/SSIM/LPIPS, task-state error) and baselines."""
