"""loadshare.plant"""
