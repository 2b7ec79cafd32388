"""loadshare.agents"""
