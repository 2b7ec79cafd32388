"""loadshare.tools"""
