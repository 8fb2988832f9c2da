"""Prefect tasks: thin wrappers around `veritas_core` calls, cached across runs on content ids.

Tasks take and return ids and paths, never large objects. Nothing here holds logic the library lacks.
"""
