"""A TI site's services run and supervised together (`site`), and two linked sites on one machine
(`demo`)."""
