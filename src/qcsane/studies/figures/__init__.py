"""Presentation primitives every study writes with: Markdown and LaTeX tables, heatmaps and curves, videos."""
