"""The paper's experiments (section 5) as studies: declared grids of ordinary runs (`grid`), run on
Ray Tune (`runner`), reported with the paper's numbers beside ours (`report`)."""
