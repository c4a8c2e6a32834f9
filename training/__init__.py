"""endosfm training: fine-tuning of SuperPoint and XFeat with E-SuperPoint's specularity loss.

See training/README.md. Entry point: ``python -m training.finetune``.
"""
