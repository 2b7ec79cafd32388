"""loadshare.bridge"""
